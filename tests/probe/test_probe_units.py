"""Probe units on executors: Ray tasks and SLURM array tasks give the rows a local probe gives; one
array index is one unit, a missing unit stops the merge by name, a bad index or executor is an error."""

from __future__ import annotations

import json

import pytest

from scr_ft.probe import EncoderSpec, ProbeConfig, run_probe
from scr_ft.probe.run import UNITS_DIR, UnitsMissing, plan_units
from scr_ft.probe.units import ProbeUnits, UnitTask, merge_units, probe_on_executor
from tests.conftest import cli

# the resume tests' smallest probe: 2 encoders (one renders) x 1 task x 2 chunks of one seed = 4 units
SETTINGS = {"epochs": 2, "eval_every": 2, "eval_episodes": 2, "horizon": 8, "video_episodes": 0, "seed_chunk": 1,
            "seeds": (0, 1), "env_workers": 0, "cpu_threads": 1, "bc_threads": 1}
WORDS = ["--encoder", "state,pixels", "--quick", "--seeds", "2", "--seed-chunk", "1", "epochs=2", "eval_every=2",
         "eval_episodes=2", "horizon=8", "video_episodes=0", "env_workers=0", "cpu_threads=1", "bc_threads=1"]


def _cfg(out, demos):
    return ProbeConfig.quick(out=str(out), demos_dir=str(demos), **SETTINGS)


def _specs():
    return [EncoderSpec("state", name="state"), EncoderSpec("pixels", name="pixels")]


def _runs(out):
    doc = json.loads((out / "results.json").read_text())
    return doc["runs"], doc["summary"]


@pytest.fixture(scope="module")
def local(light_demos, tmp_path_factory):
    """The reference: the same probe in this process, no executor."""
    out = tmp_path_factory.mktemp("local")
    result = run_probe(_specs(), _cfg(out, light_demos), progress=False)
    # pixels renders every step but the last of 2 seeds x 2 episodes of 8 steps (2 BC epochs succeed at
    # nothing), state renders nothing: the frames the bench's render floor multiplies
    assert result.eval_frames == json.loads((out / "results.json").read_text())["eval_frames"] == 2 * 2 * 8
    return _runs(out)


def test_units_are_numbered_encoder_task_chunk(tmp_path):
    plan = plan_units(_specs(), _cfg(tmp_path, tmp_path / "demos"))  # the config alone: no demos read
    assert [(u.index, u.encoder, u.task, u.seeds) for u in plan] == [
        (0, "state", "light_on", (0,)), (1, "state", "light_on", (1,)),
        (2, "pixels", "light_on", (0,)), (3, "pixels", "light_on", (1,))]


@pytest.mark.slow
def test_ray_units_merge_to_the_local_rows(light_demos, tmp_path, local, capsys):
    pytest.importorskip("ray", reason="the Ray executor needs the ray extra: pip install 'scr-ft[ray]'")
    words = ["probe", *WORDS, "--out", str(tmp_path), "--demos-dir", str(light_demos), "--executor", "ray",
             "--workers", "2"]
    assert cli(words) == 0  # a local Ray cluster, in-process
    out = capsys.readouterr().out
    assert "probe units: 4 of 4 on ray, 2 worker(s)" in out and "resumed: 4 finished unit(s)" in out
    assert _runs(tmp_path) == local  # every row came from a unit file a Ray task wrote
    units = {p: p.stat().st_mtime_ns for p in (tmp_path / UNITS_DIR).glob("*.json")}
    assert len(units) == 4
    # joining a running cluster with --resume: a cluster already up in this process stands for the one
    # `--ray-address auto` finds (the executor joins it rather than starting its own); nothing is recomputed
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        assert cli(["probe", *WORDS, "--out", str(tmp_path), "--demos-dir", str(light_demos), "--executor", "ray",
                    "--ray-address", "auto", "--resume"]) == 0
    finally:
        ray.shutdown()
    assert "resumed: 4 finished unit(s)" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / UNITS_DIR).glob("*.json")} == units
    assert _runs(tmp_path) == local


def test_several_models_and_checkpoints_are_one_encoder_each():
    from scr_ft.commands.probe import encoder_specs

    specs = encoder_specs(("scr", "random", "state"), ["base", "exports/b"],
                          ["runs/x/checkpoint-500/unet_ema", "runs/x/checkpoint-1000/unet_ema"])
    assert [(s.label, s.path, s.unet) for s in specs] == [
        ("scr@checkpoint-500/unet_ema", "base", "runs/x/checkpoint-500/unet_ema"),
        ("scr@checkpoint-1000/unet_ema", "base", "runs/x/checkpoint-1000/unet_ema"),
        ("scr@b", "exports/b", None), ("random@base", "base", None), ("random@b", "exports/b", None),
        ("state", "", None)]
    # one model: the kinds are the labels, as before; --name labels a lone encoder
    assert [s.label for s in encoder_specs(("scr", "pixels"), ["m"], [])] == ["scr", "pixels"]
    assert [s.label for s in encoder_specs(("scr",), ["m"], [], name="mine")] == ["mine"]


def test_slurm_array_one_unit_per_index_then_merge(light_demos, tmp_path, local, monkeypatch, capsys):
    out = tmp_path / "p"
    words = [*WORDS, "--demos-dir", str(light_demos), "--workers", "0"]
    assert cli(["probe", *words, "--out", str(out), "--plan"]) == 0
    assert "units: 4 (SLURM: sbatch --array=0-3" in capsys.readouterr().out
    for index in (3, 0, 2):  # out of order; index 1 "failed"
        monkeypatch.setenv("SLURM_ARRAY_TASK_ID", str(index))
        assert cli(["probe", *words, "--out", str(out), "--executor", "slurm", "--resume"]) == 0
    assert len(list((out / UNITS_DIR).glob("*.json"))) == 3 and not (out / "results.json").exists()
    capsys.readouterr()
    assert cli(["probe", *words, "--out", str(out), "--merge"]) == 2
    assert "3 of 4 unit(s) not finished" not in (err := capsys.readouterr().err) and "1 of 4 unit(s)" in err
    assert "sbatch --array=1" in err and not (out / "results.json").exists()
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "1")  # the failed index, rerun alone
    assert cli(["probe", *words, "--out", str(out), "--executor", "slurm", "--resume"]) == 0
    assert "probe units: 1 of 4" in capsys.readouterr().out
    assert cli(["probe", *words, "--out", str(out), "--merge"]) == 0
    assert _runs(out) == local
    # scr-ft compare ranks the merged encoders
    capsys.readouterr()
    assert cli(["compare", str(out / "results.json"), "--baseline", "state"]) == 0
    table = capsys.readouterr().out
    assert "pixels" in table and "state" in table


def test_bad_array_index_and_bad_executor_are_clear_errors(light_demos, tmp_path, monkeypatch, capsys):
    words = ["probe", *WORDS, "--out", str(tmp_path), "--demos-dir", str(light_demos), "--workers", "0"]
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "4")
    assert cli([*words, "--executor", "slurm"]) == 2
    assert "SLURM_ARRAY_TASK_ID 4: the probe plans 4 unit(s), array indices 0-3" in capsys.readouterr().err
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "x")
    assert cli([*words, "--executor", "slurm"]) == 2
    assert "SLURM_ARRAY_TASK_ID 'x' is not an integer" in capsys.readouterr().err
    monkeypatch.delenv("SLURM_ARRAY_TASK_ID")
    assert cli([*words, "--executor", "slurm"]) == 2
    assert "SLURM_ARRAY_TASK_ID not set" in capsys.readouterr().err
    assert cli([*words, "--executor", "dask"]) == 2
    assert "invalid choice: 'dask'" in capsys.readouterr().err
    assert cli([*words, "--executor", "local", "--merge"]) == 2
    assert "--merge and --executor local: give one" in capsys.readouterr().err
    assert not list(tmp_path.glob(f"{UNITS_DIR}/*.json"))  # nothing ran


def test_local_executor_units_and_a_crashed_unit_is_reported_alone(light_demos, tmp_path, local):
    from scr_ft.executors import LocalExecutor

    cfg = _cfg(tmp_path, light_demos)
    result = probe_on_executor(LocalExecutor(workers=0), _specs(), cfg, progress=False)
    assert result.resumed["units"] == 4 and _runs(tmp_path) == local
    units = [json.loads(p.read_text()) for p in (tmp_path / UNITS_DIR).glob("*.json")]
    assert sum(u["eval_frames"] for u in units) == 2 * 2 * 8  # each unit records what it rendered
    # a unit whose worker died is reported, with its index, not rerun forever
    work = ProbeUnits(cfg.resolve().to_dict(), _specs(), {}, resume=True)
    with pytest.raises(RuntimeError, match="unit 2: worker_crashed"):
        work(UnitTask(2, forced={0: ("worker_crashed", "the worker died")}))
    [unit] = [p for p in (tmp_path / UNITS_DIR).glob("pixels_*") if json.loads(p.read_text())["seeds"] == [0]]
    unit.unlink()
    with pytest.raises(UnitsMissing, match=r"plan indices 2\b") as e:
        merge_units(_specs(), cfg.resolve())
    assert e.value.indices == [2]


def test_a_unit_takes_one_gpu_and_renders_on_it(monkeypatch):
    import torch

    from scr_ft.probe.units import place_on_gpu

    chosen = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "set_device", chosen.append)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,5")
    for name in ("MUJOCO_GL", "MUJOCO_EGL_DEVICE_ID"):  # place_on_gpu sets both: set first, so teardown undoes them
        monkeypatch.setenv(name, "")  # (a delenv of an unset variable records nothing to restore)
        monkeypatch.delenv(name)
    assert place_on_gpu(3) == 1 and chosen == [1]
    import os

    assert os.environ["MUJOCO_EGL_DEVICE_ID"] == "5"  # EGL numbers the machine's GPUs
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert place_on_gpu(3) is None and chosen == [1]


def test_ray_reserves_one_gpu_per_unit_where_the_cluster_has_gpus():
    from types import SimpleNamespace

    from scr_ft.executors.ray import task_resources

    work = ProbeUnits({}, _specs(), {}, resume=False)
    with_gpus = SimpleNamespace(cluster_resources=lambda: {"CPU": 8.0, "GPU": 4.0})
    cpu_only = SimpleNamespace(cluster_resources=lambda: {"CPU": 8.0})
    assert task_resources(work, with_gpus) == {"num_cpus": 1, "num_gpus": 1}
    assert task_resources(work, cpu_only) == {"num_cpus": 1, "num_gpus": 0}  # a GPU request would never schedule
    # build shards ask for none, even on a GPU cluster
    assert task_resources(SimpleNamespace(), with_gpus)["num_gpus"] == 0
