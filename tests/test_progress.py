"""The progress line of long work."""

from __future__ import annotations

import io
import re

from sguide.common import progress


def test_a_resumed_runs_rate_and_eta_count_only_this_processs_work(monkeypatch) -> None:
    clock = iter([100.0, 110.0])  # constructed at t=100, updated 10 s later
    monkeypatch.setattr(progress.time, "monotonic", lambda: next(clock))
    out = io.StringIO()
    p = progress.Progress(1000, "train", every_s=0.0, stream=out, start_done=800)
    p.update(850)  # 50 steps in 10 s: 5/s, 150 left: 30 s
    line = out.getvalue()
    assert line.startswith("train: 850/1000 (85%)")
    rate, eta = re.search(r"([\d.]+)/s eta (\d+)s", line).groups()
    assert float(rate) == 5.0 and int(eta) == 30
