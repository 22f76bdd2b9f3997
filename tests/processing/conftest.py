"""Shared fixtures: a simulated session of the dome with a dark diffuse
sample and one bright texel, and its cube."""

import numpy as np
import pytest

from btfkit.config import ExposureConfig, SessionPlan, default_rig
from btfkit.processing.build import build_cube
from btfkit.reflectance import LafortuneParams
from btfkit.rig.session import run_session
from btfkit.rig.sim.dome import SimCamera, SimDome, SimLights
from btfkit.rig.sim.optics import SimScene

BRIGHT = (20, 29)


def _dot_dome():
    """The default dome with a dark diffuse sample and one bright texel."""
    dome = SimDome(default_rig(), seed=3)
    g = dome.grid
    rho_d = np.full((g.rows, g.cols, 3), 0.01)
    rho_d[BRIGHT] = 0.3
    dome.material = LafortuneParams(rho_d, np.zeros_like(rho_d), np.tile([-1.0, -1.0, 1.0], (g.rows, g.cols, 1, 1)), np.ones((g.rows, g.cols, 1)))
    dome.scene = SimScene(g, dome.material, dome.markers)
    return dome


@pytest.fixture(scope="session")
def dot_session(tmp_path_factory):
    """The dot dome captured by every camera under L00 and L07 (one 10 ms bracket)."""
    tmp = tmp_path_factory.mktemp("rect")
    dome = _dot_dome()
    rig = dome.rig
    plan = SessionPlan(sample_id="dot", lights=["L00", "L07"], exposure=ExposureConfig(mode="fixed", brackets_s=[0.01]))
    run_session(rig, plan, tmp / "s", {c.id: SimCamera(dome, c.id) for c in rig.cameras}, SimLights(dome))
    return dome, tmp / "s"


def build_dot(dome, session, out, **kw):
    from btfkit.store.dataset import open_dataset

    sc = dome.sensor_cfg
    return build_cube(open_dataset(session), dome.true_calibration(), out,
                      gain_e_per_dn=sc.gain_e_per_dn, read_noise_dn=sc.read_noise_e / sc.gain_e_per_dn, **kw)


@pytest.fixture(scope="session")
def dot_cube(dot_session, tmp_path_factory):
    dome, session = dot_session
    return dome, build_dot(dome, session, tmp_path_factory.mktemp("cube") / "c.zarr", workers=1)




@pytest.fixture(scope="session")
def build_dot_cube():
    """build_cube on a dot-dome session with the simulator's noise model."""
    return build_dot
