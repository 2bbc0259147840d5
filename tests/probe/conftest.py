"""Probe fixtures: skipped as a whole without the `probe` extra; shared tiny model and demos."""

from __future__ import annotations

import pytest

from scr_ft.probe.envs.kitchen import sim_available
from tests.conftest import built_once
from tests.conftest import one_torch_thread as _one_torch_thread

_missing = sim_available()
if _missing is not None:
    pytest.skip(f"needs the 'probe' extra (pip install 'scr-ft[probe]' / scripts/setup_probe.sh): {_missing}",
                allow_module_level=True)


one_torch_thread = pytest.fixture(autouse=True)(_one_torch_thread)


@pytest.fixture(scope="session")
def light_demos(tmp_path_factory):
    """4 light_on demos seen from the left camera at 128 px (the quick probe's demos)."""
    from scr_ft.probe.envs.demos import DemoConfig, write_demos

    cfg = DemoConfig(tasks=("light_on",), cameras=("left",), per_task=4, image_size=128)
    return built_once(tmp_path_factory, "demos", lambda root: write_demos(root, cfg, progress=False))


@pytest.fixture(scope="session")
def mw_demos(tmp_path_factory):
    """4 button-press-topdown demos from top_cap2 at 128 px (the Meta-World quick probe's demos)."""
    from scr_ft.probe.envs.demos import DemoConfig, write_demos
    from scr_ft.probe.envs.suites import METAWORLD

    if METAWORLD.sim_available() is not None:
        pytest.skip(f"needs metaworld (scripts/setup_probe.sh): {METAWORLD.sim_available()}")
    cfg = DemoConfig(suite="metaworld", tasks=("button-press-topdown",), cameras=("top_cap2",), per_task=4,
                     image_size=128)
    return built_once(tmp_path_factory, "mw_demos", lambda root: write_demos(root, cfg, progress=False))
