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


def test_figures_given_as_a_function_are_worked_out_only_for_a_line(monkeypatch) -> None:
    clock = iter([0.0, 1.0, 2.0, 6.0])  # lines are due every 5 s
    monkeypatch.setattr(progress.time, "monotonic", lambda: next(clock))
    out, calls = io.StringIO(), []

    def figures() -> str:
        calls.append(1)
        return f"figures {len(calls)}"

    p = progress.Progress(1000, "train", every_s=5.0, stream=out)
    p.update(10, figures)  # 1 s in: no line
    p.update(20, figures)  # 2 s: none
    p.update(60, figures)  # 6 s: a line
    assert len(calls) == 1 and out.getvalue().rstrip().endswith("figures 1")
    assert out.getvalue().count("\n") == 1
