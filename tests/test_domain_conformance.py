"""Every domain satisfies the same protocol (dm_control-style conformance)."""

import importlib.util

import numpy as np
import pytest

from toil.domain import Domain, Task


def all_domains():
    from domains.airplane.domain import AirplaneDomain

    domains = [AirplaneDomain(obstacles=[[1.5, 20.0, 4.0]])]
    if importlib.util.find_spec("mujoco") is not None:  # the hand needs the `manip` extra
        from domains.manip.domain import ManipDomain

        domains.append(ManipDomain())
    return domains


@pytest.mark.parametrize("domain", all_domains(), ids=lambda d: d.name)
def test_domain_conforms(domain):
    assert isinstance(domain, Domain)
    rng = np.random.default_rng(0)
    tasks = domain.sample_tasks(3, rng)
    assert len(tasks) == 3 and all(isinstance(t, Task) for t in tasks)
    again = domain.sample_tasks(3, np.random.default_rng(0))
    np.testing.assert_array_equal(tasks[0].params, again[0].params)  # randomness is passed in
    assert len(tasks[0].params) == len(domain.param_names)
    feats = domain.features(np.stack([domain.x0] * 2), tasks[0].condition)
    assert feats.shape[0] == 2 and np.all(np.isfinite(feats))
    u = np.zeros(domain.control_dim)
    res = domain.step(domain.x0, u, 0.1, tasks[0].params)
    assert res.next_state.shape == (domain.state_dim,)
    batch = domain.step_batch(np.stack([domain.x0] * 2), np.zeros((2, domain.control_dim)),
                              np.array([0.1, 0.1]), np.stack([tasks[0].params] * 2), domain.n_substeps(0.1))
    np.testing.assert_allclose(batch[0], res.next_state)
    w = domain.lqr_weights()
    assert len(w["Q"]) == domain.state_dim and len(w["R"]) == domain.control_dim + 1
    for i in domain.observed_param_indices:
        assert 0 <= i < len(domain.param_names)
