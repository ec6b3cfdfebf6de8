"""`sguide actor --load RATE --recording FILE`: a load actor.

It sends transitions recorded from a real run at RATE env steps/s instead of stepping
pybullet, so that many of them (64+ on a 2-core machine) give the replay, the learner and
the weight broadcast real traffic. Everything but the stepping is the actor service's own
(services/actor/service.py): the same outbox and ZenohSink, the same pacing by the replay's
limiter, the same weight source (the weights it holds stamp its chunks, as an actor's do),
stats, liveliness and books. It runs no policy and sends no switch episodes.
``--count K`` runs K of them in one process (`LoadActorGroup`, one thread and one
ActorService each, ids --id .. --id + K - 1): a process per load actor costs ~216 MB and
a few % of a core before sending anything, which is what 64 of them on 2 cores cannot pay.

The recording is a replay checkpoint (``<run dir>/replay/checkpoint.safetensors``, the
format of services/replay/checkpoint.py, e.g. of ``sguide train --steps 2000``): its
transitions in the order they were inserted. Each load actor starts at its own seeded
offset and wraps around at the end (a long load run repeats transitions: the books'
``duplicates_stored`` then counts those). A file that is not a replay checkpoint, is empty,
holds observations of another layout than this actor's config (sim.*), or transitions of
other experience (common/experience.py: its chunks would carry this actor's fingerprint)
is refused with an error naming the file and what differs.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from sguide.common import tensorfile
from sguide.common.config import Config, ConfigError
from sguide.common.interfaces import TransitionSink, WeightSource
from sguide.common.obs import ObsLayout
from sguide.common.policy import acting_weight_shapes
from sguide.common.transport.bus import SharedLatest
from sguide.common.types import TransitionBatch
from sguide.services.actor.service import ActorService
from sguide.services.actor.transport import limiter_feed
from sguide.services.replay.checkpoint import read_transitions
from sguide.services.replay.storage import FIELDS
from sguide.services.weights import WeightFeed


@dataclass
class Recording:
    """The transitions of a replay checkpoint, oldest first."""

    path: Path
    batch: TransitionBatch

    @property
    def size(self) -> int:
        return self.batch.size

    @classmethod
    def load(cls, path: Path, cfg: Config) -> Recording:
        """Read `path`; ConfigError if it is not a replay checkpoint with transitions of
        cfg's layout and experience."""
        layout = load_layout(cfg)
        try:
            arrays, _meta = read_transitions(Path(path), cfg)
            fields = {name: arrays[f"table/store.{name}"] for name in FIELDS}
            order = np.argsort(arrays["table/store.keys"], kind="stable")  # insertion order
        except (tensorfile.TensorFileError, OSError, KeyError) as e:
            raise ConfigError(
                f"--recording {path}: not a replay checkpoint (<run dir>/replay/"
                f"checkpoint.safetensors of a run): {type(e).__name__}: {e}"
            ) from None
        except ValueError as e:  # transitions of other experience
            raise ConfigError(f"--recording {path}: {e}") from None
        batch = TransitionBatch(
            **{name: np.asarray(fields[name], dtype=FIELDS[name][0])[order] for name in FIELDS}
        )
        if batch.size == 0:
            raise ConfigError(f"--recording {path}: the checkpoint holds no transitions")
        dim = batch.obs.shape[1] if batch.obs.ndim == 2 else -1
        if dim != layout.dim:
            raise ConfigError(
                f"--recording {path}: its observations have {dim} values, this actor's layout "
                f"({describe(layout)}) has {layout.dim}: record a run with the same world "
                f"sensor and sim.* settings"
            )
        return cls(Path(path), batch)


def describe(layout: ObsLayout) -> str:
    """A layout in words, e.g. "laser, 3 x 40 beams + 4 state values"."""
    frame = f"{layout.beams} beams" if layout.kind == "laser" else f"{layout.height}x{layout.width}"
    return (
        f"{layout.kind}, {layout.stack} x {frame} + {layout.dim - layout.sensor_size} state values"
    )


class RecordingSource:
    """Stands where the sim does for the actor service: the layout, no world, nothing to
    step (the RecordedLoop never calls it)."""

    world = None

    def __init__(self, layout: ObsLayout) -> None:
        self.layout = layout

    def close(self) -> None:
        pass


BURST_S = 0.1  # a load actor's steps come this close together (a chunk is 1 s at 50/s)


class RecordedLoop:
    """What the actor service steps in place of an ActorLoop: one recorded transition per
    env step, at most `rate` steps/s, flushed to the sink in chunks of `chunk`."""

    def __init__(
        self,
        recording: Recording,
        sink: TransitionSink,
        weights: WeightSource,
        rate: float,
        chunk: int,
        start: int,
    ) -> None:
        self.recording, self.sink, self.weights = recording, sink, weights
        self.period, self.chunk = 1.0 / rate, chunk
        self.next_row = start % recording.size
        self.env_step = 0
        self.episodes = 0  # recorded terminal transitions (reach, crash) sent
        self.version = -1
        self._rows: list[int] = []
        self._due = -float("inf")  # monotonic time of the next step
        self.poll_weights()

    def poll_weights(self) -> None:
        got = self.weights.poll(self.version)
        if got is not None:
            self.version = got[0]

    def step(self) -> None:
        """Wait for the step's time, take the next row. Steps come in bursts of BURST_S:
        ahead of time it sleeps BURST_S past the due time and catches up after (so one
        wake-up per burst, not per step: 64 actors in one process sleeping 50 times a
        second each cost the kernel more than their work); never more after a pause."""
        now = time.monotonic()
        if self._due > now:
            time.sleep(self._due - now + BURST_S)
            now = time.monotonic()
        self._due = max(self._due, now - BURST_S) + self.period
        row = self.next_row
        self.next_row = (row + 1) % self.recording.size
        self._rows.append(row)
        self.env_step += 1
        self.episodes += bool(self.recording.batch.done[row])
        if len(self._rows) >= self.chunk:
            self.poll_weights()
            self.flush()

    @property
    def transitions(self) -> int:
        """Transitions made so far (what the actor paces itself by): one per step."""
        return self.env_step

    def flush(self, final: bool = False) -> None:
        """Hand the chunk's rows to the sink (`final` as ActorLoop's: nothing waits here)."""
        if not self._rows:
            return
        rows, self._rows = np.asarray(self._rows), []
        self.sink.add_transitions(
            TransitionBatch(*(f[rows] for f in self.recording.batch)), self.version
        )


def load_layout(cfg: Config) -> ObsLayout:
    """The observation layout of cfg's world and sensor (no pybullet client)."""
    from sguide.common.sim.env import layout_for

    return layout_for(cfg.sim, cfg.sim.world)


class LoadActorService(ActorService):
    """An ActorService whose steps are a recording's transitions, sent at `rate` steps/s."""

    def __init__(
        self,
        cfg: Config,
        actor_id: int,
        logger: logging.Logger,
        run_dir: Path | None,
        steps: int | None,
        rate: float,
        recording: Recording,
    ) -> None:
        """Built by a LoadActorGroup, which checks `rate` and reads `recording` once."""
        layout = load_layout(cfg)
        self.recording = recording
        self.rate = float(rate)
        super().__init__(cfg, actor_id, logger, run_dir, steps, source=RecordingSource(layout))
        logger.info(
            "load actor %d: %d recorded transitions of %s at %g env steps/s",
            actor_id,
            recording.size,
            recording.path,
            rate,
        )

    def initial_weights(self) -> dict:
        return {}  # nothing acts on them: only their version stamps the chunks

    def make_loop(self) -> RecordedLoop:
        start = int(np.random.default_rng(self.seed()).integers(self.recording.size))
        return RecordedLoop(
            self.recording, self.sink, self.weights, self.rate, self.cfg.actor.chunk, start
        )


class LoadActorGroup:
    """`sguide actor --load` (K = `--count`, default 1): K load actors in one process,
    ids `first_id` .. `first_id` + K - 1, on one Zenoh session. Each is a whole LoadActorService (its own outbox, books, pacing,
    weight source, stats and liveliness token: the replay, the learner and `sguide status`
    see K actors) stepped by its own thread; the recording is read once. One process per
    load actor costs ~216 MB and a few % of a core before it sends anything, so 64 of them
    swamp 2 cores; a few groups do not. A member that fails stops the group: the error
    propagates (exit code 1 or 2), the others close cleanly."""

    def __init__(
        self,
        cfg: Config,
        first_id: int,
        count: int,
        logger: Callable[[int], logging.Logger],
        run_dir: Path | None,
        steps: int | None,
        rate: float,
        recording: Path,
    ) -> None:
        """`logger(actor_id)`: each member's logger."""
        if count < 1:
            raise ConfigError(f"--count must be >= 1, got {count!r}")
        if not rate > 0:
            raise ConfigError(f"--load must be > 0 env steps/s, got {rate!r}")
        shared = Recording.load(recording, cfg)
        ids = range(first_id, first_id + count)
        self.members = [
            LoadActorService(cfg, i, logger(i), run_dir, steps, rate, shared) for i in ids
        ]
        self.errors: list[BaseException] = []
        self.weight_feed: WeightFeed | None = None
        self.limiter_feed: SharedLatest | None = None

    def connect(self, session: zenoh.Session, stop: threading.Event) -> None:
        """Connect the members one after the other: the first waits for the replay and
        the weights, the others find them there. They share one subscription to the
        weights and one to the limiter: the process receives (and decodes, and checks)
        each broadcast once, not K times."""
        first = self.members[0]
        run = first.cfg.bus.run_id
        shapes = acting_weight_shapes(first.source.layout, first.cfg)
        self.weight_feed = WeightFeed(session, run, shapes, first.experience)
        self.limiter_feed = limiter_feed(session, run)
        for member in self.members:
            member.weight_feed, member.limiter_feed = self.weight_feed, self.limiter_feed
            member.connect(session, stop)
            if stop.is_set():
                return

    def _each(self, work: Callable[[LoadActorService], None], stop: threading.Event) -> None:
        """`work(member)` in a thread per member; the first error stops the others."""

        def guarded(member: LoadActorService) -> None:
            try:
                work(member)
            except BaseException as e:  # re-raised by the caller's thread below
                self.errors.append(e)
                stop.set()

        threads = [
            threading.Thread(target=guarded, args=(m,), name=f"load-{m.actor_id}", daemon=True)
            for m in self.members
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()

    def run(self, stop: threading.Event) -> None:
        self._each(lambda member: member.run(stop), stop)
        if self.errors:
            raise self.errors[0]

    def close(self) -> None:
        """Close every member at once (each drains its outbox for up to actor.drain_s)."""
        errors_before = len(self.errors)
        self._each(lambda member: member.close(), threading.Event())
        if self.weight_feed is not None:
            self.weight_feed.close()
            self.limiter_feed.close()
        if len(self.errors) > errors_before:
            raise self.errors[errors_before]
