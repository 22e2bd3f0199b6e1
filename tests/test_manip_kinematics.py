"""Fingertip kinematics of the hand (domains/manip/kinematics.py) and the fingertip features."""

import numpy as np
import pytest
import torch

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("cma")
pytest.importorskip("pytorch_kinematics")

from domains.manip.domain import ManipDomain  # noqa: E402
from domains.manip.model import N_HAND, NQ, OBJ_POS, TIP_SITES  # noqa: E402
from toil.errors import ConfigError  # noqa: E402


@pytest.fixture(scope="module")
def domain():
    return ManipDomain(fingertip_features=True)


@pytest.fixture(scope="module")
def instance(domain):
    """Another cylinder than the nominal one the kinematics were built from: the hand is the same."""
    return domain.model_for(np.array([0.01, -0.005, 0.05, 0.032, 0.14]))


def random_hands(model, n=20, seed=0):
    """Hand configurations uniform over the servo-target ranges (palm yaw / pitch / roll too)."""
    lo, hi = np.asarray(model.actuator_ctrlrange).T
    q = np.random.default_rng(seed).uniform(lo, hi, size=(n, N_HAND))
    q[0] = 0.0  # and the zero configuration
    return q


def mujoco_tips(model, qpos) -> np.ndarray:
    """MuJoCo's own fingertip site positions (n, 3, 3) for full qpos rows."""
    data = mujoco.MjData(model)
    out = []
    for row in np.atleast_2d(qpos):
        data.qpos[:len(row)] = row
        mujoco.mj_kinematics(model, data)
        out.append([data.site(s).xpos.copy() for s in TIP_SITES])
    return np.array(out)


def test_pk_fingertips_match_mujocos_sites(domain, instance):
    q = random_hands(instance)
    assert np.all(np.abs(q[1:, 3:6]) > 0.0)  # the palm turns (yaw, pitch, roll) in all but the first
    got = domain.kinematics.tip_positions_torch(q).numpy()
    assert got.shape == (len(q), 3, 3)
    np.testing.assert_allclose(got, mujoco_tips(instance, q), rtol=0, atol=1e-6)


def test_numpy_fk_evaluates_the_same_chain_as_pk(domain, instance):
    kin = domain.kinematics
    q = random_hands(instance, n=64, seed=1)
    torch_tips = kin.tip_positions_torch(q)
    assert torch_tips.dtype == torch.float64
    np.testing.assert_allclose(kin.tip_positions(q), torch_tips.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(kin.tip_positions(q[3]), kin.tip_positions(q)[3:4], rtol=0, atol=1e-15)


def test_fingertip_features_are_tips_relative_to_the_cylinder(domain, instance):
    plain = ManipDomain()
    state = domain.x0.copy()
    state[:N_HAND] = random_hands(instance, n=2, seed=2)[1]
    state[OBJ_POS] = [0.03, -0.02, 0.001]
    cond = np.array([0.01, -0.005, 0.05])
    base, feats = plain.features(state[None], cond), domain.features(state[None], cond)
    assert plain._kinematics is None  # the default never builds (nor imports) pytorch-kinematics
    assert feats.shape == (1, base.shape[1] + 9)
    np.testing.assert_array_equal(feats[:, -3:], cond[None])  # condition_weight scales the last columns
    np.testing.assert_array_equal(feats[:, :base.shape[1] - 3], base[:, :-3])
    tips = mujoco_tips(instance, state[None, :NQ])[0] - state[OBJ_POS]
    np.testing.assert_allclose(feats[0, base.shape[1] - 3:-3], tips.reshape(-1), rtol=0, atol=1e-6)


@pytest.mark.parametrize("bad", ["yes", 1, None])
def test_fingertip_features_must_be_a_bool(bad):
    with pytest.raises(ConfigError, match="domain.fingertip_features"):
        ManipDomain(fingertip_features=bad)
