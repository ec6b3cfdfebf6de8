"""learner.device: resolution and refusals, the CPU path unchanged, CPU data out, checkpoints
across devices; the CUDA tests run only where torch sees a GPU (scripts/gpu-check.sh)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import free_port
from test_learner import make_batch, make_episode

from sguide.bench import learner as bench_learner
from sguide.common.config import ConfigError, load_config, preset_overrides
from sguide.common.nets import seeded_nets
from sguide.common.obs import ObsLayout
from sguide.services.learner.checkpoint import load_learner, save_learner
from sguide.services.learner.learner import AUTO_CUDA_MIN_BATCH, Learner, resolve_device
from sguide.services.learner.service import main as learner_main

LASER = ObsLayout("laser", 3)
HAS_CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not HAS_CUDA, reason="torch sees no CUDA device")
without_cuda = pytest.mark.skipif(HAS_CUDA, reason="checks the refusal on a machine without CUDA")


def train(learner: Learner, seed: int, updates: int) -> list[np.ndarray]:
    """`updates` DDPG updates with a switch update every 5th; the priorities returned."""
    rng = np.random.default_rng(seed)
    priorities = []
    for i in range(updates):
        priorities.append(learner.update(make_batch(rng, learner.cfg.ddpg.batch_size))[0])
        if i % 5 == 4:
            learner.update_switch([make_episode(rng, learner)])
    return priorities


def assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert set(a) == set(b)
    different = [k for k in a if a[k].dtype != b[k].dtype or not torch.equal(a[k], b[k])]
    assert not different, different


# ----------------------------------------------------------------------------- resolution


def test_auto_is_cuda_only_for_large_batches_where_torch_sees_a_gpu():
    # The fused CPU engine stays the default at the paper's batch of 32, GPU or not.
    assert resolve_device("auto", batch_size=32) == torch.device("cpu")
    big = resolve_device("auto", batch_size=AUTO_CUDA_MIN_BATCH)
    assert big.type == ("cuda" if HAS_CUDA else "cpu")
    assert resolve_device("cpu", batch_size=AUTO_CUDA_MIN_BATCH) == torch.device("cpu")


@pytest.mark.parametrize("value", ["gpu", "CPU", "cuda:", "cuda:x", "cuda:-1", "cpu:0", ""])
def test_a_bad_device_name_is_refused_naming_the_key(value):
    with pytest.raises(ConfigError, match=r"learner\.device must be auto, cpu, cuda or cuda:N"):
        load_config(None, [f"learner.device={value}"])
    with pytest.raises(ConfigError, match=r"learner\.device must be auto, cpu, cuda or cuda:N"):
        resolve_device(value)


@without_cuda
@pytest.mark.parametrize("value", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_without_cuda_is_refused_when_the_learner_is_built(value):
    cfg = load_config(None, [f"learner.device={value}"])  # a valid name: the file loads
    with pytest.raises(ConfigError, match=rf"learner\.device = {value}: CUDA is not available"):
        Learner(LASER, cfg, 0)
    with pytest.raises(ConfigError, match=r"Learner\(device=...\): learner\.device = cuda"):
        Learner(LASER, load_config(), 0, device="cuda")


@without_cuda
def test_the_learner_service_stops_at_start_on_cuda_without_cuda(tmp_path, capsys):
    """Exit 2 with the message before connecting (no router listens: a connect would be 1)."""
    rc = learner_main(
        [
            "--connect", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(tmp_path),
            "--set", "learner.device=cuda", "--set", "viz.sink=off",
        ]
    )  # fmt: skip
    assert rc == 2
    assert "learner.device = cuda: CUDA is not available" in capsys.readouterr().err
    assert not (tmp_path / "learner" / "progress.json").exists()


@without_cuda
def test_one_process_training_stops_at_start_on_cuda_without_cuda(tmp_path):
    from sguide.services.train import Trainer

    cfg = load_config(None, ["learner.device=cuda", f"train.out={tmp_path}", "viz.sink=off"])
    with pytest.raises(ConfigError, match=r"learner\.device = cuda: CUDA is not available"):
        Trainer(cfg, quiet=True)
    assert not (tmp_path / "metrics.csv").exists()


# ----------------------------------------------------------------------------- the CPU path


@pytest.mark.parametrize("preset", [None, "paper"])
def test_an_explicit_cpu_learner_is_bitwise_the_default(preset):
    cfg = load_config(None, preset_overrides(preset))
    default, cpu = Learner(LASER, cfg, 4), Learner(LASER, cfg, 4, device="cpu")
    cfg_cpu = load_config(None, [*preset_overrides(preset), "learner.device=cpu"])
    configured = Learner(LASER, cfg_cpu, 4)
    if not HAS_CUDA:  # then the default is the CPU, with its fused engine
        assert default.device == torch.device("cpu") and default.impl == "fused"
    assert cpu.impl == configured.impl == "fused"
    runs = [train(learner, 9, 30) for learner in (default, cpu, configured)]
    if not HAS_CUDA:
        assert all(np.array_equal(a, b) for a, b in zip(runs[0], runs[1], strict=True))
        assert_same_state(default.state_dict(), cpu.state_dict())
    assert all(np.array_equal(a, b) for a, b in zip(runs[1], runs[2], strict=True))
    assert_same_state(cpu.state_dict(), configured.state_dict())


def test_nets_to_moves_the_actor_squash_constants_too():
    """The meta device stands in for a GPU: every parameter and the squash's plain tensors
    must follow (nn.Module.to alone leaves the latter on the CPU)."""
    nets = seeded_nets(LASER, load_config(), 0).to(torch.device("meta"))
    modules = [nets.perception, nets.actor, nets.critic, nets.switch, nets.baseline, nets.critic2]
    params = [p for m in modules if m is not None for p in m.parameters()]
    assert params and all(p.device.type == "meta" for p in params)
    squash = nets.actor.squash
    assert all(getattr(squash, f).device.type == "meta" for f in ("slope", "scale", "offset"))


def test_a_cpu_checkpoint_resumes_in_a_default_learner(tmp_path):
    cfg = load_config()
    first = Learner(LASER, cfg, 1, device="cpu")
    train(first, 2, 12)
    path = save_learner(tmp_path / "checkpoint.safetensors", first, cfg, {})
    resumed = Learner(LASER, cfg, 99)  # another init, overwritten by the checkpoint
    load_learner(path, resumed)
    assert_same_state(first.state_dict(), resumed.state_dict())  # copies, no arithmetic
    # exact on the CPU; a GPU (auto) resumes the same state with its own rounding
    tol = 0.0 if resumed.device.type == "cpu" else 1e-4
    a, b = train(first, 3, 6), train(resumed, 3, 6)
    for pa, pb in zip(a, b, strict=True):
        np.testing.assert_allclose(pb, pa, atol=tol, rtol=10 * tol)


def test_bench_learner_reports_its_device(capsys):
    rc = bench_learner.main(["--device", "cpu", "--updates", "5", "--repeats", "1", "--batch", "8"])
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0
    assert report["device"] == "cpu" and report["engine"] == "fused" and report["batch"] == 8
    assert report["hidden"] == 100


def test_bench_learner_takes_config_overrides(capsys):
    argv = ["--device", "cpu", "--updates", "5", "--repeats", "1", "--set", "ddpg.hidden=16"]
    assert bench_learner.main(argv) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["hidden"] == 16
    with pytest.raises(SystemExit) as e:
        bench_learner.main(["--set", "ddpg.hiden=16"])
    assert e.value.code == 2
    assert "unknown key ddpg.hiden" in capsys.readouterr().err


@without_cuda
def test_bench_learner_refuses_cuda_without_cuda(capsys):
    with pytest.raises(SystemExit) as e:
        bench_learner.main(["--device", "cuda"])
    assert e.value.code == 2
    assert "--device: learner.device = cuda: CUDA is not available" in capsys.readouterr().err


# ----------------------------------------------------------------------------- CUDA


@needs_cuda
def test_auto_on_cuda_is_the_plain_engine_and_fused_is_refused():
    learner = Learner(LASER, load_config(), 0)
    assert learner.device.type == "cuda" and learner.impl == "plain"
    with pytest.raises(ConfigError, match=r"ddpg\.impl = fused runs on the CPU only"):
        Learner(LASER, load_config(), 0, impl="fused", device="cuda")


@needs_cuda
@pytest.mark.parametrize("preset", [None, "paper"])
@pytest.mark.parametrize("batch", [32, 256])
def test_cuda_updates_match_the_cpu_within_tolerance(preset, batch):
    overrides = [*preset_overrides(preset), f"ddpg.batch_size={batch}"]
    cfg = load_config(None, overrides)
    cpu = Learner(LASER, cfg, 5, impl="plain", device="cpu")
    gpu = Learner(LASER, cfg, 5, device="cuda")
    assert_same_state(cpu.state_dict(), gpu.state_dict())  # the same start on both
    pc, pg = train(cpu, 6, 20), train(gpu, 6, 20)
    for a, b in zip(pc, pg, strict=True):
        assert isinstance(b, np.ndarray) and b.dtype == np.float32
        np.testing.assert_allclose(b, a, atol=1e-4, rtol=1e-3)
    sc, sg = cpu.state_dict(), gpu.state_dict()
    assert all(v.device.type == "cpu" for v in sg.values())
    for k in sc:
        torch.testing.assert_close(sg[k], sc[k], atol=1e-4, rtol=1e-3, msg=k)
    weights = gpu.policy_weights()
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in weights.values())
    assert set(weights) == set(cpu.policy_weights())


@needs_cuda
def test_checkpoints_move_between_cuda_and_cpu(tmp_path):
    cfg = load_config()
    gpu = Learner(LASER, cfg, 1, device="cuda")
    train(gpu, 2, 12)
    on_gpu = save_learner(tmp_path / "gpu.safetensors", gpu, cfg, {})
    cpu = Learner(LASER, cfg, 77, device="cpu")  # the fused engine: both move at once
    load_learner(on_gpu, cpu)
    assert_same_state(gpu.state_dict(), cpu.state_dict())  # copies, no arithmetic
    train(cpu, 3, 6)
    on_cpu = save_learner(tmp_path / "cpu.safetensors", cpu, cfg, {})
    back = Learner(LASER, cfg, 55, device="cuda")
    load_learner(on_cpu, back)
    assert_same_state(cpu.state_dict(), back.state_dict())
    a, b = train(cpu, 4, 6), train(back, 4, 6)
    for pa, pb in zip(a, b, strict=True):
        np.testing.assert_allclose(pb, pa, atol=1e-4, rtol=1e-3)
