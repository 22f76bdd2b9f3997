import pytest

from btfkit.rig.sim.light_controller import SimLightController

# Short enough that a fault costs a fraction of a second, long enough that a
# loaded 2-core machine answers well inside it (the simulator replies in ~1 ms).
TIMEOUT_S = 0.25


@pytest.fixture
def sim(tmp_path):
    with SimLightController("SIM-0001", link_dir=tmp_path, seed=1) as s:
        yield s


@pytest.fixture
def lc(sim):
    from btfkit.rig.lights.client import LightController

    c = LightController(sim.port, timeout_s=TIMEOUT_S, retries=3, keepalive=False, guard=False)
    with c:
        yield c
