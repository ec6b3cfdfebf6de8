"""What the benchmarks that run the real stack share: a stack started,
watched until it is warm, and stopped again whatever happens."""

from __future__ import annotations

import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sguide.common.net import free_port


@contextmanager
def warm_stack(
    prefix: str,
    actors: int,
    overrides: list[str],
    warmup: float,
    ready: Callable[[Any, dict], bool],
    what: str = "the learner to start updating",
) -> Iterator[tuple[Any, str, Any, Any]]:
    """`sguide up` of `actors` actors (a new run id under a temp dir, a free port), watched
    until `ready(watch, snapshot)` or `warmup` s (RuntimeError naming the logs); yields
    (stack, run id, session, watch) and stops the stack on the way out."""
    from sguide.services.stack import Stack
    from sguide.services.stack_watch import connect_watch
    from sguide.services.supervisor_conf import StackOptions

    run_id = f"{prefix}-{uuid.uuid4().hex[:8]}"
    with tempfile.TemporaryDirectory(prefix=f"sguide-{prefix}-") as tmp:
        opts = StackOptions(
            run_id=run_id,
            run_dir=Path(tmp) / run_id,
            port=free_port(),
            actors=actors,
            overrides=overrides,
        )
        stack = Stack(opts)
        stack.start()
        opened = None
        try:
            deadline = time.monotonic() + warmup
            while opened is None:
                if time.monotonic() > deadline or not stack.running():
                    raise RuntimeError(f"the stack's router did not come up; logs: {stack.log_dir}")
                opened = connect_watch(opts.endpoint, run_id)
            session, watch = opened
            print(f"  {actors} actor(s): waiting for {what}...", flush=True)
            while True:
                watch.update()
                snap = watch.snapshot()
                if ready(watch, snap):
                    break
                if time.monotonic() > deadline or not stack.running():
                    raise RuntimeError(
                        f"the stack did not warm up within {warmup:g} s (last: actors "
                        f"{snap['actors_alive']}, replay {snap['replay_size']}, learner "
                        f"{snap['learner_step']}); logs: {stack.log_dir}"
                    )
                time.sleep(0.1)
            yield stack, run_id, session, watch
        finally:
            if opened is not None:
                opened[1].close()
                opened[0].close()
            leftovers = stack.stop()
            if leftovers:
                print(f"  warning: killed leftover processes {leftovers}", file=sys.stderr)
