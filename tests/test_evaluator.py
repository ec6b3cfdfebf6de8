"""DDPG-alone evaluation: `PolicyEvaluator` on a real pybullet env, its message, and the
`sguide evaluator` service in a real `sguide up` stack (supervisord, Zenoh on 127.0.0.1, a
free port, multicast off). Every wait is bounded; processes are stopped in `finally`."""

from __future__ import annotations

import csv
import dataclasses
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from helpers import Stack as ServiceStack
from helpers import free_port

from sguide.common.config import Config, load_config
from sguide.common.policy import acting_weight_shapes
from sguide.common.policy_file import load_policy_file, read_policy_file
from sguide.common.sim import layout_for
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.viz import Viz
from sguide.common.viz.read import read_rrd, scalar_series
from sguide.services.evaluator import EVAL_FIELDS, EvaluationStopped, PolicyEvaluator
from sguide.services.evaluator.service import main as evaluator_main
from sguide.services.evaluator.service import next_due
from sguide.services.stack import Stack, stack_pids
from sguide.services.stack_watch import connect_watch
from sguide.services.status import one_line, report
from sguide.services.supervisor_conf import StackOptions

GOALS = 20  # on the default stage goal set of seed 12345: zero weights 0/20, steering 2/20


def _cfg(*extra: str) -> Config:
    return load_config(None, [f"train.eval_episodes={GOALS}", *extra])


def zero_weights(cfg: Config, layout) -> dict[str, np.ndarray]:
    """An actor that drives straight on at mid speed whatever it sees."""
    return {k: np.zeros(s, np.float32) for k, s in acting_weight_shapes(layout, cfg).items()}


def steering_weights(cfg: Config, layout, gain: float = 3.0) -> dict[str, np.ndarray]:
    """An actor that turns toward the goal: ω ∝ tanh(gain · y_goal), through ReLU pairs
    (the goal's (x, y) in the robot frame are the observation's last two values)."""
    w = zero_weights(cfg, layout)
    y = layout.dim - 1
    w["actor.fc0.weight"][0, y], w["actor.fc0.weight"][1, y] = 1.0, -1.0
    w["actor.fc1.weight"][0, 0] = w["actor.fc1.weight"][1, 1] = 1.0
    w["actor.out.weight"][1, 0], w["actor.out.weight"][1, 1] = gain, -gain
    return w


def eval_rows(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "eval.csv").open(newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert reader.fieldnames == EVAL_FIELDS
    return rows


# ----------------------------------------------------------------------------- PolicyEvaluator


def test_evaluator_records_every_result_keeps_the_best_and_keeps_it_across_a_restart(
    tmp_path: Path,
) -> None:
    cfg = _cfg()
    cfg.viz = dataclasses.replace(cfg.viz, sink="save", dir=str(tmp_path / "viz"))
    viz = Viz.open(cfg.viz, "evaltest", "evaluator", 0, tmp_path)
    ev = PolicyEvaluator(cfg, tmp_path, viz)
    zero, steer = zero_weights(cfg, ev.layout), steering_weights(cfg, ev.layout)
    assert ev.best_success == -1.0 and ev.last_learner_step is None and len(ev.goals) == GOALS

    first = ev.evaluate(zero, env_step=1000, learner_step=100)
    assert first.episodes == GOALS and first.success_rate == 0.0
    # The first evaluation is the best so far, whatever its success.
    _, meta = read_policy_file(tmp_path / "policy_best.safetensors")
    assert meta["learner_step"] == "100"
    better = ev.evaluate(steer, env_step=2000, learner_step=200)
    assert better.success_rate > first.success_rate
    worse = ev.evaluate(zero, env_step=3000, learner_step=300)
    assert worse == first  # fixed goals, no noise: the same weights score the same
    viz.close()

    policy, _ = load_policy_file(tmp_path / "policy_best.safetensors")
    obs = np.random.default_rng(0).uniform(-0.5, 0.5, (8, ev.layout.dim)).astype(np.float32)
    obs[:, -1] = np.linspace(-2, 2, 8)  # goals left and right: the steering actor turns
    _, meta = read_policy_file(tmp_path / "policy_best.safetensors")
    assert meta["learner_step"] == "200" and float(meta["success_rate"]) == better.success_rate
    assert np.allclose(np.sign(policy.act(obs)[:, 1]), np.sign(obs[:, -1]))

    rows = eval_rows(tmp_path)
    assert [r["learner_step"] for r in rows] == ["100", "200", "300"]
    assert [r["env_step"] for r in rows] == ["1000", "2000", "3000"]
    assert [float(r["success_rate"]) for r in rows] == [0.0, better.success_rate, 0.0]
    for r in rows:
        rates = float(r["success_rate"]) + float(r["crash_rate"]) + float(r["timeout_rate"])
        assert rates == pytest.approx(1.0) and r["episodes"] == str(GOALS)

    # On the Rerun view: curves/eval/* at the rows' env steps.
    recorded = read_rrd(sorted((tmp_path / "viz").glob("evaluator-0*.rrd")))
    steps, values = scalar_series(recorded["curves/eval/success_rate"], "env_step")
    assert steps.tolist() == [1000, 2000, 3000]
    assert values.tolist() == [0.0, better.success_rate, 0.0]

    # A restarted evaluator rebuilds the best from eval.csv: an equal score is no new best.
    again = PolicyEvaluator(cfg, tmp_path, Viz.disabled())
    assert again.best_success == better.success_rate and again.last_learner_step == 300
    assert again.evaluate(steer, env_step=4000, learner_step=400) == better
    _, meta = read_policy_file(tmp_path / "policy_best.safetensors")
    assert meta["learner_step"] == "200"
    assert len(eval_rows(tmp_path)) == 4
    again.close()
    ev.close()


def test_without_a_best_file_the_next_evaluation_writes_one(tmp_path: Path) -> None:
    cfg = _cfg("train.eval_episodes=3")
    ev = PolicyEvaluator(cfg, tmp_path, Viz.disabled())
    ev.evaluate(steering_weights(cfg, ev.layout), env_step=10, learner_step=1)
    (tmp_path / "policy_best.safetensors").unlink()
    ev.close()
    again = PolicyEvaluator(cfg, tmp_path, Viz.disabled())
    assert again.best_success == -1.0  # rows, but no file: no best to keep
    again.evaluate(zero_weights(cfg, again.layout), env_step=20, learner_step=2)
    assert read_policy_file(tmp_path / "policy_best.safetensors")[1]["learner_step"] == "2"
    again.close()


def test_a_stopped_evaluation_records_nothing(tmp_path: Path) -> None:
    cfg = _cfg("train.eval_episodes=3")
    ev = PolicyEvaluator(cfg, tmp_path, Viz.disabled())
    calls = []

    def stop_after_ten() -> None:
        calls.append(1)
        if len(calls) > 10:
            raise EvaluationStopped

    with pytest.raises(EvaluationStopped):
        ev.evaluate(zero_weights(cfg, ev.layout), 10, 1, between_steps=stop_after_ten)
    assert len(calls) == 11
    assert not (tmp_path / "eval.csv").exists()
    assert not (tmp_path / "policy_best.safetensors").exists()
    ev.close()


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("env_step,success_rate\n10,0.5\n", "is not the evaluator's"),
        (",".join(EVAL_FIELDS) + "\n10,1,abc,0,1,0,3,1.0\n", "line 2: success_rate 'abc'"),
        (",".join(EVAL_FIELDS) + "\n10,,0.5,0,0.5,0,3,1.0\n", "line 2: learner_step ''"),
    ],
)
def test_a_bad_eval_csv_is_refused_naming_the_file(
    tmp_path: Path, text: str, expected: str
) -> None:
    (tmp_path / "eval.csv").write_text(text)
    with pytest.raises(ValueError, match="eval.csv") as info:
        PolicyEvaluator(_cfg("train.eval_episodes=1"), tmp_path, Viz.disabled())
    assert expected in str(info.value)


def test_evaluations_are_due_at_each_next_multiple() -> None:
    assert next_due(None, 100) == 100
    assert next_due(100, 100) == 200
    assert next_due(250, 100) == 300  # a late evaluation: the next multiple after it


# ----------------------------------------------------------------------------- the message


def _eval_message(**changes: object) -> m.EvalMessage:
    fields = {
        "env_step": 5000,
        "learner_step": 4000,
        "success_rate": 0.75,
        "crash_rate": 0.2,
        "timeout_rate": 0.05,
        "mean_return": 2.5,
        "episodes": 100,
        "best_success": 0.8,
        "time": 1.7e9,
    }
    fields.update(changes)
    return m.EvalMessage(**fields)


def test_eval_message_round_trips() -> None:
    msg = _eval_message()
    assert m.decode_eval(m.encode(msg)) == msg
    assert m.decode_any(m.encode(msg)) == msg


@pytest.mark.parametrize(
    ("field", "value", "reason"),
    [
        ("success_rate", 1.5, "range"),
        ("best_success", -0.1, "range"),
        ("mean_return", float("nan"), "not_finite"),
        ("episodes", 0, "range"),
        ("learner_step", -1, "range"),
        ("crash_rate", "0.2", "type"),
    ],
)
def test_a_bad_eval_message_is_refused_naming_the_field(
    field: str, value: object, reason: str
) -> None:
    if reason != "type":  # the sender checks values too (a type is the encoder's to coerce)
        with pytest.raises(m.MessageError) as sent:
            m.encode(_eval_message(**{field: value}))
        assert field in str(sent.value)
    # On receipt, from a sender that does not check.
    fields = {**dataclasses.asdict(_eval_message()), field: value}
    with pytest.raises(m.MessageError) as received:
        m.decode_eval(m.pack("eval", fields, m.DEFAULT_LIMITS))
    assert received.value.reason == reason and field in str(received.value)


@pytest.mark.parametrize(
    ("setting", "expected"),
    [("evaluator.eval_every=0", "evaluator.eval_every"), ("evaluator.nice=25", "evaluator.nice")],
)
def test_the_service_refuses_a_bad_config(
    setting: str, expected: str, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = evaluator_main(["--connect", f"tcp/127.0.0.1:{free_port()}", "--set", setting])
    assert rc == 2 and expected in capsys.readouterr().err


# ----------------------------------------------------------------------------- the service


# The evaluator services of the tests below: a small goal set, due every 100 learner steps.
EVALUATOR_SETS = [
    *("--set", f"train.eval_episodes={GOALS}", "--set", "evaluator.eval_every=100"),
    *("--set", "evaluator.stats_every_s=0.25", "--set", "viz.sink=off"),
]


def start_evaluator(stack: ServiceStack) -> None:
    """Start `sguide evaluator` alone (EVALUATOR_SETS) and wait for its first stats."""
    stack.start_service("evaluator", "evaluator", *EVALUATOR_SETS)
    stack.wait_for("the evaluator's stats", lambda: "next_eval_step" in stack.values("evaluator"))


def publish_weights(pub: bus.LatestPublisher, version: int, weights: dict) -> None:
    pub.put(m.encode(m.WeightsMessage(version, version, time.time(), weights)))


@pytest.mark.slow
def test_service_evaluates_due_weights_only_and_goes_on_after_a_restart(
    tmp_path: Path, free_port: int
) -> None:
    """The test publishes the weights itself (as the learner would): the evaluator alone."""
    cfg = _cfg()
    layout = layout_for(cfg.sim, cfg.sim.world)
    stack = ServiceStack(tmp_path, free_port)
    try:
        stack.start_router()
        weights = bus.LatestPublisher(stack.session, keys.weights(stack.run_id))
        start_evaluator(stack)
        publish_weights(weights, 50, steering_weights(cfg, layout))  # not due yet
        stack.wait_for(
            "weights v50 to arrive",
            lambda: stack.values("evaluator").get("weight_version") == 50,
        )
        assert stack.values("evaluator")["evaluations"] == 0
        assert not (stack.run_dir / "eval.csv").exists()
        bad = {**steering_weights(cfg, layout), "actor.out.bias": np.zeros(3, np.float32)}
        publish_weights(weights, 90, bad)
        stack.wait_for(
            "the misshapen weights to be refused",
            lambda: stack.values("evaluator").get("weights_rejected", 0) >= 1,
        )
        publish_weights(weights, 120, steering_weights(cfg, layout))
        stack.wait_for(
            "the evaluation of v120", lambda: stack.values("evaluator").get("evaluations") == 1
        )
        v = stack.values("evaluator")
        assert v["eval_learner_step"] == 120 and v["next_eval_step"] == 200
        assert v["policy_success"] == v["policy_best_success"] > 0.0  # the steering actor
        rows = eval_rows(stack.run_dir)
        assert [(r["learner_step"], r["env_step"]) for r in rows] == [("120", "0")]  # no replay
        assert float(rows[0]["success_rate"]) == v["policy_success"]
        assert stack.stop("evaluator") == 0
        assert "final: " in stack.log("evaluator")

        # Restarted: the last row and the best come back from the run directory.
        stack.latest.pop(("evaluator", "0"))
        stack.start_service("evaluator2", "evaluator", *EVALUATOR_SETS)
        stack.wait_for(
            "the new evaluator's stats",
            lambda: (
                "next_eval_step" in stack.values("evaluator")
                and "stopped" not in stack.values("evaluator")
            ),
        )
        v = stack.values("evaluator")
        assert v["next_eval_step"] == 200 and v["evaluations"] == 0
        assert v["policy_success"] == v["policy_best_success"] == float(rows[0]["success_rate"])
        publish_weights(weights, 200, zero_weights(cfg, layout))
        stack.wait_for(
            "the evaluation of v200", lambda: stack.values("evaluator").get("evaluations") == 1
        )
        assert stack.values("evaluator")["policy_success"] == 0.0
        assert stack.values("evaluator")["policy_best_success"] == float(rows[0]["success_rate"])
        _, meta = read_policy_file(stack.run_dir / "policy_best.safetensors")
        assert meta["learner_step"] == "120"  # zero weights did worse: the best stays
        assert [r["learner_step"] for r in eval_rows(stack.run_dir)] == ["120", "200"]
        assert stack.stop("evaluator2") == 0
        weights.close()
        assert stack.stop("router") == 0
    finally:
        stack.close()


@pytest.mark.slow
def test_weights_out_before_the_replay_is_heard_are_tagged_with_its_env_step(
    tmp_path: Path, free_port: int
) -> None:
    """An evaluator that gets due weights before the replay's first stats waits for them
    (a few seconds at most), so its row says where the run was, not env step 0."""
    cfg = _cfg()
    layout = layout_for(cfg.sim, cfg.sim.world)
    stack = ServiceStack(tmp_path, free_port)
    try:
        stack.start_router()
        weights = bus.LatestPublisher(stack.session, keys.weights(stack.run_id))
        replay_stats = stack.session.declare_publisher(keys.stats(stack.run_id, "replay", "0"))
        start_evaluator(stack)
        publish_weights(weights, 120, steering_weights(cfg, layout))
        time.sleep(1.5)  # long enough for an evaluation to start on the weights alone
        replay_stats.put(m.encode(m.StatsMessage("replay", "0", time.time(), {"inserted": 777})))
        stack.wait_for(
            "the evaluation of v120", lambda: stack.values("evaluator").get("evaluations") == 1
        )
        assert [(r["learner_step"], r["env_step"]) for r in eval_rows(stack.run_dir)] == [
            ("120", "777")
        ]
        assert stack.stop("evaluator") == 0
        replay_stats.undeclare()
        weights.close()
        assert stack.stop("router") == 0
    finally:
        stack.close()


def test_the_service_refuses_a_bad_eval_csv_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "eval.csv").write_text("env_step,success_rate\n10,0.5\n")
    args = ["--connect", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(tmp_path)]
    sets = ["--set", "evaluator.nice=0", "--set", "viz.sink=off"]  # nice=0: this is pytest
    assert evaluator_main([*args, *sets]) == 2
    assert f"{tmp_path / 'eval.csv'}: header" in capsys.readouterr().err


# ----------------------------------------------------------------------------- in the stack


@pytest.mark.slow
def test_evaluator_in_the_stack_writes_policy_best_and_reports_policy_success(
    tmp_path: Path,
) -> None:
    run_id = f"ev-{uuid.uuid4().hex[:8]}"
    opts = StackOptions(
        run_id=run_id,
        run_dir=tmp_path / run_id,
        port=free_port(),
        actors=1,
        overrides=[
            "replay.min_size=200",
            "viz.sink=off",
            "learner.broadcast_every=50",
            "evaluator.eval_every=100",
            "evaluator.stats_every_s=0.25",
            "train.eval_episodes=5",
        ],
    )
    stack = Stack(opts)
    stack.start()
    opened = None
    run_dir = opts.directory
    try:
        deadline = time.monotonic() + 240
        snap: dict = {}

        def replay_counted_rows() -> list[dict[str, str]]:
            """Rows whose env steps came from the replay's books (past min_size: the
            learner stepped). The very first may say 0: no replay stats heard yet."""
            if not (run_dir / "eval.csv").is_file():
                return []
            return [r for r in eval_rows(run_dir) if int(r["env_step"]) >= 200]

        while snap.get("policy_success") is None or not replay_counted_rows():
            assert stack.running() and time.monotonic() < deadline, (
                f"no policy success reported; last snapshot {snap}; logs in {stack.log_dir}:\n"
                + (stack.log_dir / "evaluator.log").read_text(errors="replace")[-3000:]
            )
            if opened is None:
                opened = connect_watch(opts.endpoint, run_id)
            else:
                opened[1].update()
                snap = opened[1].snapshot()
            time.sleep(0.2)
        assert (run_dir / "policy_best.safetensors").is_file()
        _, meta = read_policy_file(run_dir / "policy_best.safetensors")
        assert int(meta["learner_step"]) >= 100
        rows = eval_rows(run_dir)
        assert all(int(r["learner_step"]) >= 100 and r["episodes"] == "5" for r in rows)
        for name in ("env_step", "learner_step"):
            assert [int(r[name]) for r in rows] == sorted(int(r[name]) for r in rows)

        # Both success figures, labelled, in the progress line and in `sguide status`.
        assert 0.0 <= snap["policy_success"] <= 1.0 and snap["evaluator_alive"]
        line = one_line(snap)
        assert f"policy success {snap['policy_success']:.2f}" in line
        assert "guided success " in line and " | success" not in line
        text = report(snap, [opts.endpoint])
        assert "guided success" in text and f"policy success {snap['policy_success']:.2f}" in text

        # The newest result on sg/<run>/eval, for a late joiner too, matching a row.
        inbox = bus.Inbox.latest(opened[0], keys.eval_result(run_id))
        try:
            got = inbox.recv(30.0)
        finally:
            inbox.close()
        assert got is not None, "no cached evaluation result on sg/<run>/eval"
        msg = m.decode_eval(got.payload)
        matching = [r for r in eval_rows(run_dir) if int(r["learner_step"]) == msg.learner_step]
        assert matching and float(matching[0]["success_rate"]) == msg.success_rate
        assert msg.episodes == 5 and msg.best_success >= msg.success_rate
    finally:
        if opened is not None:
            opened[1].close()
            opened[0].close()
        leftovers = stack.stop()
    assert leftovers == [] and stack_pids(stack.mark) == []
    assert "final: " in (stack.log_dir / "evaluator.log").read_text()


def test_a_random_world_run_is_evaluated_on_validation_worlds_never_the_held_out_set(
    tmp_path: Path,
) -> None:
    from sguide.common.sim.worldgen import HELD_OUT_SEEDS
    from sguide.services.evaluator.evaluator import EVAL_WORLDS

    cfg = load_config(None, ["sim.world=random", f"train.eval_episodes={EVAL_WORLDS}"])
    ev = PolicyEvaluator(cfg, tmp_path, Viz.disabled())
    try:
        worlds = [w for w, _ in ev.sets]
        assert len(worlds) == EVAL_WORLDS == len({w.name for w in worlds})
        assert all(len(goals) == 1 for _, goals in ev.sets)
        for w in worlds:  # generated worlds are named after their seed
            seed = int("".join(c for c in w.name if c.isdigit()))
            assert not HELD_OUT_SEEDS[0] <= seed < HELD_OUT_SEEDS[1], w.name
        again = PolicyEvaluator(cfg, tmp_path / "again", Viz.disabled())
        assert [w.name for w, _ in again.sets] == [w.name for w in worlds]  # fixed, seeded
        again.close()
        result = ev.evaluate(zero_weights(cfg, ev.layout), env_step=10, learner_step=10)
        assert result.episodes == EVAL_WORLDS
    finally:
        ev.close()
