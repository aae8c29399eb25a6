"""The setup foundation (casadical.observations.setup): rows of a setup join every solver's problem.

A setup that holds half of the PUMA poses as its own observation must give the fit of all poses (the
same stacked least-squares problem in another row order), and a setup parameter off the chain must
leave the robot's rows untouched.
"""

from __future__ import annotations

import numpy as np
import pytest

from casadical.kinematics import Kinematics
from casadical.model import Element
from casadical.observations.position import PositionObservation
from casadical.observations.setup import Setup
from casadical.problem import Options, prepare
from casadical.problems import puma560
from casadical.solvers import calibrate


class _OwnPoses(PositionObservation):
    """Positions at their own joint values (the stack passes the main data's Q: ignored)."""

    def __init__(self, P, Q, kin):
        super().__init__(P)
        self.Q, self.kin = Q, kin

    def residual(self, kin, eta, Q):
        return super().residual(self.kin, eta, self.Q)

    def jacobian(self, kin, eta, Q):
        return super().jacobian(self.kin, eta, self.Q)

    def separable(self, kin, r, Q):
        return super().separable(self.kin, r, self.Q)

    def drc(self, kin, r, t, Q):
        return super().drc(self.kin, r, t, self.Q)


class _MorePoses(Setup):
    kind = "more-poses"

    def __init__(self, Q, P):
        self.Q, self.P = Q, P

    def observations(self, free_model, kinematics):
        return [_OwnPoses(self.P, self.Q, kinematics(frozenset()))]


@pytest.fixture(scope="module")
def puma():
    return puma560()


@pytest.mark.parametrize("method", ["two-step", "varpro", "standard", "scipy-lm"])
def test_setup_rows_join_the_fit(puma, method):
    m, meas = puma.model, puma.data
    half, rest = meas.subset(np.arange(12)), meas.subset(np.arange(12, meas.M))
    a = calibrate(m, meas, method)
    b = calibrate(m, half, method, setups=[_MorePoses(rest.q_internal(m), rest.p)])
    assert a.success and b.success
    assert b.cost == pytest.approx(a.cost, rel=1e-9)
    np.testing.assert_allclose(b.eta, a.eta, atol=1e-5)


def test_setup_parameters_are_off_the_chain(puma):
    m = puma.model
    els = [Element("T", "C", "I", a, v, group="setup.point.A") for a, v in zip("XYZ", (1.0, 2.0, 3.0))]
    m2 = m.with_setup(els)
    assert m2.names[-3:] == ["setup.point.A.tx", "setup.point.A.ty", "setup.point.A.tz"]
    assert m2.chain_only().names == m.names
    Q = np.random.default_rng(0).uniform(-1, 1, (5, m.n_joints))
    p1, J1 = Kinematics(m).jacobian_batch(m.eta_nominal, Q)
    p2, J2 = Kinematics(m2).jacobian_batch(m2.eta_nominal, Q)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(J2[:, : m.n_params], J1)
    assert not J2[:, m.n_params :].any()
    with pytest.raises(ValueError, match="setup"):
        m.with_setup([Element("T", "C", "I", "X", 0.0, group="tool")])


def test_unobservable_setup_parameter_is_fixed(puma):
    """A setup parameter no row sees is along a null direction of the stacked rows: fixed, with a message."""

    class Idle(_MorePoses):
        def elements(self, model):
            return [Element("T", "C", "I", "X", 5.0, group="setup.idle.A")]

    m, meas = puma.model, puma.data
    with pytest.warns(UserWarning, match="not determined"):
        prep = prepare(m, meas.subset(np.arange(12)), Options(), setups=[Idle(meas.q_internal(m)[12:], meas.p[12:])])
    assert "setup.idle.A.tx" in prep.fixed


def test_ipopt_refuses_setups_clearly(puma):
    m, meas = puma.model, puma.data
    res = None
    with pytest.raises(ValueError, match="ipopt takes tool positions and poses only"):
        res = calibrate(
            m, meas.subset(np.arange(12)), "ipopt", setups=[_MorePoses(meas.q_internal(m)[12:], meas.p[12:])]
        )
    assert res is None
