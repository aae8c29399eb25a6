"""Symbolic kinematics: forward solution, the p = R(r, q) t + c(r, q) factorisation, AD, batching."""

from __future__ import annotations

import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from casadical.kinematics import Kinematics, pose_error_vector
from casadical.model import Element, RobotModel, load_model

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"


# ---------------------------------------------------------------------------
# helpers


def random_chain(rng: np.random.Generator, n_joints: int = 7) -> RobotModel:
    """A random serial chain with ``n_joints`` joints (one of them prismatic).

    Each joint group holds random orthogonal (multiple of 90°) known rotations,
    one or two identified rotations, one or two identified translations, a
    known translation and sometimes a known non-orthogonal rotation, in random
    order, followed by the joint. The tool has identified translations along
    x, y, z and a known rotation.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_joints : int

    Returns
    -------
    RobotModel
    """
    axes = "XYZ"
    prismatic = int(rng.integers(1, n_joints))  # never the first joint
    els: list[Element] = []
    for j in range(n_joints):
        group = [
            Element("R", "C", "K", axes[rng.integers(3)], float(90 * rng.integers(-2, 3)))
            for _ in range(rng.integers(0, 3))
        ]
        group += [
            Element("R", "C", "I", a, float(rng.uniform(-5, 5)))
            for a in map(str, rng.choice(list(axes), size=rng.integers(1, 3), replace=False))
        ]
        group += [
            Element("T", "C", "I", a, float(rng.uniform(-500, 500)))
            for a in map(str, rng.choice(list(axes), size=rng.integers(1, 3), replace=False))
        ]
        group.append(Element("T", "C", "K", axes[rng.integers(3)], float(rng.uniform(-200, 200))))
        if rng.random() < 0.5:
            group.append(Element("R", "C", "K", axes[rng.integers(3)], float(rng.uniform(-30, 30))))
        order = rng.permutation(len(group))
        els += [group[k] for k in order]
        els.append(Element("T" if j == prismatic else "R", "A", "K", axes[rng.integers(3)], 0.0))
    els += [Element("T", "C", "I", a, float(rng.uniform(-100, 100))) for a in axes]
    els.append(Element("R", "C", "K", "Y", 90.0))
    return RobotModel((False, False, False, True, True, True), tuple(els), "<random chain>")


def _rot(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    if axis == 0:
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == 1:
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def reference_fk(model: RobotModel, q: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """Forward solution as the plain product of the appendix A 4×4 T matrices (numpy).

    Independent of :mod:`casadical.kinematics`.

    Parameters
    ----------
    model : RobotModel
    q : ndarray (n,)
        Joint values in internal units (rad / mm).
    eta : ndarray (N,)
        Parameters in internal units.
    """
    T = np.eye(4)
    iq = ip = 0
    for e in model.elements:
        if e.is_active:
            v = q[iq]
            iq += 1
        elif e.is_identified:
            v = eta[ip]
            ip += 1
        else:
            v = e.internal_value
        A = np.eye(4)
        if e.kind == "R":
            A[:3, :3] = _rot(e.axis_index, v)
        else:
            A[e.axis_index, 3] = v
        T = T @ A
    return T


def random_point(model: RobotModel, rng: np.random.Generator, spread: str = "wide"):
    """Random joints and parameters (internal units).

    ``wide``: rotations anywhere in ±π and translations in ±1000 mm;
    ``near``: the nominal parameters plus small errors.
    """
    q = np.array([rng.uniform(-math.pi, math.pi) if e.kind == "R" else rng.uniform(0, 500) for e in model.joints])
    is_rot = np.isin(np.arange(model.n_params), model.rot_index)
    if spread == "wide":
        eta = np.where(is_rot, rng.uniform(-math.pi, math.pi, model.n_params), rng.uniform(-1000, 1000, model.n_params))
    else:
        eta = model.eta_nominal + np.where(
            is_rot, rng.uniform(-0.03, 0.03, model.n_params), rng.uniform(-3, 3, model.n_params)
        )
    return q, eta


MODEL_NAMES = ["puma560", "gmf_sr110", "arm7", "random7"]


@pytest.fixture(scope="module", params=MODEL_NAMES)
def robot(request):
    """(model, Kinematics) for each test robot."""
    if request.param == "random7":
        model = random_chain(np.random.default_rng(20240601))
    else:
        model = load_model(PROBLEMS / request.param / "model.txt")
    return model, Kinematics(model)


def test_random_chain_shape():
    m = random_chain(np.random.default_rng(20240601))
    assert m.n_joints == 7 and m.n_prismatic == 1
    assert any(e.kind == "T" and not e.is_identified and not e.is_active for e in m.elements)
    assert m.n_rot >= 7 and m.n_trans >= 10


# ---------------------------------------------------------------------------
# forward solution against an independent product of T matrices


def test_fk_equals_product_of_t_matrices(robot):
    model, kin = robot
    rng = np.random.default_rng(1)
    for _ in range(5):
        q, eta = random_point(model, rng)
        T = kin.fk(q, eta).full()
        Tref = reference_fk(model, q, eta)
        scale = max(1.0, np.abs(Tref[:3, 3]).max(), np.abs(model.split(eta)[1]).sum())
        np.testing.assert_allclose(T[:3, :3], Tref[:3, :3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], Tref[:3, 3], rtol=0, atol=1e-12 * scale)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        np.testing.assert_allclose(kin.position(q, eta).full().ravel(), T[:3, 3], rtol=0, atol=1e-12 * scale)


def test_puma_home_pose(puma_model):
    """At q = 0 with nominal parameters the PUMA tool sits at a hand-computed point."""
    kin = Kinematics(puma_model)
    p = kin.position(np.zeros(6), puma_model.eta_nominal).full().ravel()
    np.testing.assert_allclose(p, reference_fk(puma_model, np.zeros(6), puma_model.eta_nominal)[:3, 3], atol=1e-9)
    # translations only along x/y of frames that are orthogonal rotations of the base: integer mm
    np.testing.assert_allclose(p, np.round(p), atol=1e-9)


# ---------------------------------------------------------------------------
# 5. the factorisation p = R(r, q) t + c(r, q)


def test_factorisation_equals_fk(robot):
    model, kin = robot
    rng = np.random.default_rng(2)
    c_norm = 0.0
    for spread in ("wide", "near"):
        for _ in range(6):
            q, eta = random_point(model, rng, spread)
            r, t = model.split(eta)
            R, c = (x.full() for x in kin.rc(r, q))
            assert R.shape == (3, model.n_trans) and c.shape == (3, 1)
            p = kin.fk(q, eta).full()[:3, 3]
            scale = max(1.0, np.abs(p).max(), np.abs(t).sum())
            np.testing.assert_allclose(R @ t + c.ravel(), p, rtol=0, atol=1e-12 * scale)
            np.testing.assert_allclose(kin.p_rt(r, t, q).full().ravel(), p, rtol=0, atol=1e-12 * scale)
            # columns of R are unit vectors (rotated axes)
            np.testing.assert_allclose(np.linalg.norm(R, axis=0), 1.0, atol=1e-12)
            c_norm = max(c_norm, np.linalg.norm(c))
    if model.source == "<random chain>":
        assert c_norm > 1.0  # known translations and the prismatic joint live in c
    else:
        assert c_norm == 0.0  # the problem models have no known translations


# ---------------------------------------------------------------------------
# 6. R does not depend on t


def test_rc_has_no_t_input(robot):
    _, kin = robot
    assert kin.rc.n_in() == 2
    assert kin.rc.name_in() == ["r", "q"]
    assert kin.rc.name_out() == ["R", "c"]
    assert kin.p_rt.name_in() == ["r", "t", "q"]


def test_p_is_exactly_linear_in_t(robot):
    model, kin = robot
    r = ca.SX.sym("r", model.n_rot)
    t = ca.SX.sym("t", model.n_trans)
    q = ca.SX.sym("q", model.n_joints)
    p = kin.p_rt(r, t, q)
    assert ca.depends_on(p, t)
    Jt = ca.jacobian(p, t)
    assert not ca.depends_on(Jt, t)
    assert ca.jacobian(Jt, t).nnz() == 0
    for i in range(3):
        assert ca.hessian(p[i], t)[0].nnz() == 0
    R, c = kin.rc(r, q)
    assert not ca.depends_on(R, t) and not ca.depends_on(c, t)
    assert ca.depends_on(R, q)
    if model.n_rot:
        assert ca.depends_on(R, r)
    # ∂p/∂t is R and p − R t is c, symbolically evaluated at random points
    check = ca.Function("check", [r, t, q], [Jt - R, p - ca.mtimes(R, t) - c])
    rng = np.random.default_rng(3)
    for _ in range(3):
        qq, eta = random_point(model, rng)
        rr, tt = model.split(eta)
        d1, d2 = check(rr, tt, qq)
        assert np.abs(d1.full()).max() == 0.0
        assert np.abs(d2.full()).max() < 1e-9


def test_position_linear_in_translational_eta(robot):
    """The eta-form position (used by fk) is linear in the translational entries too."""
    model, kin = robot
    q = ca.SX.sym("q", model.n_joints)
    eta = ca.SX.sym("eta", model.n_params)
    p = kin.position(q, eta)
    et = eta[list(model.trans_index)]
    J = ca.jacobian(p, et)
    assert ca.jacobian(J, et).nnz() == 0
    assert not ca.depends_on(J, et)


# ---------------------------------------------------------------------------
# 7. AD derivatives against central finite differences


def _central_differences(f, x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Central differences of a vector function f at x with steps h (one column per entry of x)."""
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h[i]
        cols.append((np.ravel(f(x + e)) - np.ravel(f(x - e))) / (2 * h[i]))
    return np.column_stack(cols)


def _assert_jacobian_close(J: np.ndarray, Jfd: np.ndarray, rel: float = 1e-6) -> None:
    """Column-wise relative comparison: |J − Jfd| ≤ rel · max(1, max|J[:, j]|)."""
    scale = np.maximum(1.0, np.abs(J).max(axis=0))
    err = np.abs(J - Jfd).max(axis=0) / scale
    assert err.max() < rel, f"worst column {int(np.argmax(err))}: relative error {err.max():.3g}"


def _steps(model: RobotModel, eta: np.ndarray) -> np.ndarray:
    h = 1e-6 * np.maximum(1.0, np.abs(eta))
    h[model.rot_index] = 1e-6
    return h


def test_position_jacobian_vs_finite_differences(robot):
    model, kin = robot
    rng = np.random.default_rng(4)
    for spread in ("near", "wide"):
        q, eta = random_point(model, rng, spread)
        p, J = kin.position_jacobian(q, eta)
        J = J.full()
        assert J.shape == (3, model.n_params)
        np.testing.assert_allclose(p.full().ravel(), kin.position(q, eta).full().ravel(), rtol=0, atol=1e-12)
        Jfd = _central_differences(lambda x: kin.position(q, x).full(), eta, _steps(model, eta))
        _assert_jacobian_close(J, Jfd)
        # translational columns are R
        r, _ = model.split(eta)
        np.testing.assert_allclose(J[:, model.trans_index], kin.rc(r, q)[0].full(), rtol=0, atol=1e-12)


def test_drc_vs_finite_differences(robot):
    model, kin = robot
    rng = np.random.default_rng(5)
    for spread in ("near", "wide"):
        q, eta = random_point(model, rng, spread)
        r, t = model.split(eta)
        D = kin.drc(r, t, q).full()
        assert D.shape == (3, model.n_rot)
        Dfd = _central_differences(lambda x: kin.p_rt(x, t, q).full(), r, np.full(r.size, 1e-6))
        _assert_jacobian_close(D, Dfd)
        # the same numbers as the rotational columns of the eta Jacobian
        J = kin.position_jacobian(q, eta)[1].full()
        np.testing.assert_allclose(D, J[:, model.rot_index], rtol=0, atol=1e-9)


def test_pose_error_jacobian_vs_finite_differences(robot):
    model, kin = robot
    rng = np.random.default_rng(6)
    q, eta = random_point(model, rng, "near")
    _, eta_m = random_point(model, rng, "near")
    Tm = kin.fk(q, eta_m).full()
    Tm[:3, :3] += rng.normal(0, 1e-3, (3, 3))  # measured rotations are not quite orthonormal
    e, J = (x.full() for x in kin.pose_error_jacobian(q, eta, Tm))
    assert e.shape == (6, 1) and J.shape == (6, model.n_params)
    np.testing.assert_allclose(e, kin.pose_error(q, eta, Tm).full(), rtol=0, atol=1e-12)
    Jfd = _central_differences(lambda x: kin.pose_error(q, x, Tm).full(), eta, _steps(model, eta))
    _assert_jacobian_close(J, Jfd)


# ---------------------------------------------------------------------------
# pose error of eq. 2.6


def _skew_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix exp([phi]×) (Rodrigues)."""
    th = np.linalg.norm(phi)
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]]) / th
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def test_pose_error_recovers_small_tool_frame_motion(robot):
    model, kin = robot
    rng = np.random.default_rng(7)
    q, eta = random_point(model, rng, "near")
    Tc = kin.fk(q, eta).full()
    np.testing.assert_allclose(kin.pose_error(q, eta, Tc).full().ravel(), 0.0, atol=1e-9)
    d = np.array([0.3, -0.2, 0.5])
    phi = np.array([2e-5, -1e-5, 3e-5])
    D = np.eye(4)
    D[:3, :3] = _skew_exp(phi)
    D[:3, 3] = d
    Tm = Tc @ D  # a motion expressed in the calculated tool frame
    e = kin.pose_error(q, eta, Tm).full().ravel()
    np.testing.assert_allclose(e[:3], d, rtol=0, atol=1e-9)
    np.testing.assert_allclose(e[3:], phi, rtol=1e-8, atol=1e-13)
    np.testing.assert_allclose(pose_error_vector(Tc, Tm), e, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------
# 8. batched helpers against per-pose evaluation


@pytest.mark.parametrize("M", [1, 5])
def test_batched_helpers_equal_per_pose(robot, M):
    model, kin = robot
    rng = np.random.default_rng(8 + M)
    _, eta = random_point(model, rng, "near")
    Q = np.array([random_point(model, rng)[0] for _ in range(M)])
    r, t = model.split(eta)
    N, NR, NT = model.n_params, model.n_rot, model.n_trans

    T = kin.fk_batch(eta, Q)
    P = kin.positions(eta, Q)
    p_st, J_st = kin.jacobian_batch(eta, Q)
    RB, cB = kin.rc_batch(r, Q)
    DB = kin.drc_batch(r, t, Q)
    Tm = np.array([reference_fk(model, Q[k], eta + 1e-3) for k in range(M)])
    e_st, Je_st = kin.pose_errors(eta, Q, Tm)
    assert T.shape == (M, 4, 4) and P.shape == (M, 3)
    assert p_st.shape == (3 * M,) and J_st.shape == (3 * M, N)
    assert RB.shape == (3 * M, NT) and cB.shape == (3 * M,) and DB.shape == (3 * M, NR)
    assert e_st.shape == (6 * M,) and Je_st.shape == (6 * M, N)

    for k in range(M):
        rows = slice(3 * k, 3 * k + 3)
        np.testing.assert_allclose(T[k], kin.fk(Q[k], eta).full(), rtol=0, atol=1e-12 * 1e3)
        np.testing.assert_allclose(P[k], kin.position(Q[k], eta).full().ravel(), rtol=0, atol=1e-9)
        p1, J1 = kin.position_jacobian(Q[k], eta)
        np.testing.assert_allclose(p_st[rows], p1.full().ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(J_st[rows], J1.full(), rtol=0, atol=1e-9)
        R1, c1 = kin.rc(r, Q[k])
        np.testing.assert_allclose(RB[rows], R1.full(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(cB[rows], c1.full().ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(DB[rows], kin.drc(r, t, Q[k]).full(), rtol=0, atol=1e-9)
        e1, Je1 = kin.pose_error_jacobian(Q[k], eta, Tm[k])
        np.testing.assert_allclose(e_st[6 * k : 6 * k + 6], e1.full().ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(Je_st[6 * k : 6 * k + 6], Je1.full(), rtol=0, atol=1e-9)

    # eq. 4.3: R_B t + c_B are the predicted positions
    np.testing.assert_allclose(RB @ t + cB, P.ravel(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(P, T[:, :3, 3], rtol=0, atol=1e-12 * 1e3)
    np.testing.assert_allclose(p_st, P.ravel(), rtol=0, atol=1e-9)


def test_batched_helpers_accept_one_pose_as_vector(puma_model):
    kin = Kinematics(puma_model)
    q = np.radians([10.0, 20, 30, 40, 50, 60])
    eta = puma_model.eta_nominal
    np.testing.assert_allclose(kin.positions(eta, q)[0], kin.position(q, eta).full().ravel(), atol=1e-9)
    assert kin.mapped("position", 1) is kin.mapped("position", 1)  # cached


def test_positions_distinct_poses_are_not_mixed(gmf_model):
    """Batch order is pose order (a transposition bug would swap poses or coordinates)."""
    kin = Kinematics(gmf_model)
    Q = np.radians([[0, 0, 0, 0, 0, 0], [90, 0, 0, 0, 0, 0], [0, 45, -30, 10, 20, 30]])
    eta = gmf_model.eta_nominal
    P = kin.positions(eta, Q)
    for k in range(3):
        np.testing.assert_allclose(P[k], reference_fk(gmf_model, Q[k], eta)[:3, 3], atol=1e-9)


def test_puma_nominal_jacobian_rank(puma_model):
    """At the nominal PUMA values the tool point is on joint six's axis: rank 25 of 27.

    Documents problems/puma560/README.md; j6.rx/ry and j6.tx/ty are then
    inseparable from positions.
    """
    kin = Kinematics(puma_model)
    rng = np.random.default_rng(9)
    Q = rng.uniform(-math.pi, math.pi, (40, 6))
    _, J = kin.jacobian_batch(puma_model.eta_nominal, Q)
    s = np.linalg.svd(J, compute_uv=False)
    assert s[-3] / s[0] > 1e-6 and s[-2] / s[0] < 1e-12
    null = np.linalg.svd(J)[2][-2:]
    j6 = [puma_model.names.index(n) for n in ("j6.rx", "j6.ry", "j6.tx", "j6.ty")]
    np.testing.assert_allclose(np.linalg.norm(null[:, j6], axis=1), 1.0, atol=1e-9)
    # with the tool point off the axis the rank is full
    eta = puma_model.eta_nominal.copy()
    eta[puma_model.names.index("tool.tx")] = 20.0
    s = np.linalg.svd(kin.jacobian_batch(eta, Q)[1], compute_uv=False)
    assert s[-1] / s[0] > 1e-8
