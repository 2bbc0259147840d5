"""The small protocol's harness tells a good input from a bad one: privileged state beats pooled pixels.

A reduced budget of `--protocol small` (one task, the moving kitchen, fixed demo / evaluation /
training seeds): the object state plus the kitchen's shift must give a higher closed-loop success
rate than an 8 x 8 x 3 average-pooled image. Deterministic on CPU (MuJoCo, one torch thread).
"""

from __future__ import annotations

from scr_ft.probe import EncoderSpec, ProbeConfig, run_probe


def test_state_beats_pixels_on_fixed_seeds(tmp_path):
    cfg = ProbeConfig.small(tasks=("slide_open",), demos_per_task=6, eval_episodes=6, parallel_envs=6, seeds=(0,),
                            epochs=150, eval_every=150, horizon=100, video_episodes=0, out=str(tmp_path / "p"),
                            cache_dir="-")
    result = run_probe([EncoderSpec("state"), EncoderSpec("pixels")], cfg, progress=False)
    state, pixels = result.mean_se("state")[0], result.mean_se("pixels")[0]
    print(f"state {state:.2f} pixels {pixels:.2f}")
    assert state > pixels, result.to_dict()["summary"]
    assert state >= 0.5
