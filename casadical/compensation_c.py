"""Generated C for compensation: ``NAME_compensate(q_in, q_out, status)``, a controller-side program filter.

It computes the defined solution of :mod:`casadical.compensation` for a joint target ``q_in``: the
intended pose is ``T_reg·FK_nom(q_in)`` (the pose when the robot has ≥ 6 joints and the calibrated model
has orientation measurements, else the position), the seed is ``q_in``, and at most
:data:`~casadical.compensation.MAX_ITER` bounded minimum-norm Gauss–Newton steps with the exact Jacobian
are taken, stopping at convergence. The steps, the residuals, the Jacobian and the singularity measure are
CasADi-generated from the same expressions the Python solver compiles; the C around them only loops,
tests and takes the sign of det J (LU with partial pivoting). No heap: every buffer is on the stack.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import casadi as ca
import numpy as np

from . import compensation as cp
from .codegen import c_comment_text, check_prefix, compile_command, mark_unused_parameters
from .model import RobotModel

__all__ = [
    "compensate_c_functions",
    "export_compensate_c",
    "export_compensate_c_for",
    "NativeCompensator",
    "STATUS_CODES",
]

#: ``*status`` values
STATUS_CODES = {"ok": 0, "unreachable": 1, "singular": 2, "joint-limit": 3}


def compensate_c_functions(comp: cp.Compensator, prefix: str, pose: bool) -> dict[str, ca.Function]:
    """``start(q_in) → x`` (the intended pose T_reg·FK_nom(q_in), seed q_in) and the solver's ``step(x)``."""
    cal, nom = comp.cal, comp.nom
    n = cal.n_joints
    q = ca.SX.sym("q_in", n)
    T = ca.mtimes(ca.DM(comp.T_reg), cp._kin(nom).fk(q, ca.DM(nom.eta_nominal)))
    x0 = ca.vertcat(q, q, T[:3, 3], ca.reshape(T[:3, :3], 9, 1))
    x = ca.SX.sym("x", 2 * n + 12)
    outs = cp.kernel_function(cal, pose)(x, ca.DM(cal.eta_nominal))
    return {
        "start": ca.Function(f"{prefix}_comp_start", [q], [ca.densify(x0)], ["q_in"], ["x"]),
        "step": ca.Function(
            f"{prefix}_comp_step",
            [x],
            [ca.densify(o) for o in outs],
            ["x"],
            ["q_next", "step", "pos_res", "rot_res", "pivot_ratio", "J"],
        ),
    }


def _c_double(v: float) -> str:
    if math.isinf(v):
        return "INFINITY" if v > 0 else "-INFINITY"
    return repr(float(v))


_WRAPPER = r"""
/* ---- NAME_compensate: the loop, the tests and det J around the generated kernels ---- */
#define NAME_CMP_N @N@
#define NAME_CMP_M @M@
#define NAME_CMP_NX (2 * NAME_CMP_N + 12)

static double NAME_cmp_det_sign(double a[NAME_CMP_M * NAME_CMP_N]) {
  /* sign of det of the square J (column-major, M == N), LU with partial pivoting; 0 if singular or NaN */
  int i, j, k, p;
  double s = 1.0, t, piv;
  for (k = 0; k < NAME_CMP_N; ++k) {
    p = k;
    for (i = k + 1; i < NAME_CMP_N; ++i)
      if (fabs(a[i + k * NAME_CMP_N]) > fabs(a[p + k * NAME_CMP_N])) p = i;
    piv = a[p + k * NAME_CMP_N];
    if (!(piv != 0.0) || !isfinite(piv)) return 0.0;
    if (p != k) {
      s = -s;
      for (j = 0; j < NAME_CMP_N; ++j) {
        t = a[k + j * NAME_CMP_N]; a[k + j * NAME_CMP_N] = a[p + j * NAME_CMP_N]; a[p + j * NAME_CMP_N] = t;
      }
    }
    if (piv < 0.0) s = -s;
    for (i = k + 1; i < NAME_CMP_N; ++i) {
      t = a[i + k * NAME_CMP_N] / piv;
      for (j = k + 1; j < NAME_CMP_N; ++j) a[i + j * NAME_CMP_N] -= t * a[k + j * NAME_CMP_N];
    }
  }
  return s;
}

int NAME_compensate_target(const double q_in[NAME_CMP_N], const double target[12], double q_out[NAME_CMP_N],
                           int *status) {
  static const double lower[NAME_CMP_N] = {@LOWER@};
  static const double upper[NAME_CMP_N] = {@UPPER@};
  const casadi_real *arg[@SZ_ARG@];
  casadi_real *res[@SZ_RES@];
  casadi_int iw[@SZ_IW@];
  casadi_real w[@SZ_W@];
  double x[NAME_CMP_NX], qn[NAME_CMP_N], J[NAME_CMP_M * NAME_CMP_N];
  double step = 0.0, pos = 0.0, rot = 0.0, ratio = 0.0, ratio0 = 0.0, sign = 0.0, sign0 = 0.0;
  int k, j, conv = 0, phase = NAME_CMP_M < NAME_CMP_N ? 1 : 2;
  for (j = 0; j < NAME_CMP_N; ++j) x[j] = x[NAME_CMP_N + j] = q_in[j];
  for (j = 0; j < 12; ++j) x[2 * NAME_CMP_N + j] = target[j];
  for (k = 0; k <= @MAX_ITER@; ++k) { /* step k from q_k unless q_k is converged; k = MAX only tests */
    if (phase == 1) for (j = 0; j < NAME_CMP_N; ++j) x[NAME_CMP_N + j] = x[j]; /* onto the target first */
    arg[0] = x; res[0] = qn; res[1] = &step; res[2] = &pos; res[3] = &rot; res[4] = &ratio; res[5] = J;
    NAME_comp_step(arg, res, iw, w, 0);
    if (!isfinite(ratio)) ratio = 0.0;
    if (NAME_CMP_M == NAME_CMP_N) sign = NAME_cmp_det_sign(J);
    if (k == 0) { ratio0 = ratio; sign0 = sign; }
    conv = step <= @TOL_STEP@ && pos <= @TOL_POS@ && (!@POSE@ || rot <= @TOL_ROT@);
    if (conv && phase == 1) { /* on the target: now slide to the point closest to the seed */
      phase = 2;
      conv = 0;
      for (j = 0; j < NAME_CMP_N; ++j) x[NAME_CMP_N + j] = q_in[j];
      continue;
    }
    if (conv || k == @MAX_ITER@) break;
    for (j = 0; j < NAME_CMP_N; ++j) x[j] = qn[j];
  }
  for (j = 0; j < NAME_CMP_N; ++j) q_out[j] = x[j];
  if (!conv) *status = ratio0 < @UNCONV@ ? 2 : 1;
  else if (ratio < @SING@) *status = 2;
  else if (NAME_CMP_M == NAME_CMP_N && sign != sign0) *status = 2;
  else {
    *status = 0;
    for (j = 0; j < NAME_CMP_N; ++j)
      if (q_out[j] < lower[j] - 1e-12 || q_out[j] > upper[j] + 1e-12) *status = 3;
  }
  return k;
}

int NAME_compensate(const double q_in[NAME_CMP_N], double q_out[NAME_CMP_N], int *status) {
  const casadi_real *arg[@SZ_ARG@];
  casadi_real *res[@SZ_RES@];
  casadi_int iw[@SZ_IW@];
  casadi_real w[@SZ_W@];
  double x[NAME_CMP_NX];
  arg[0] = q_in; res[0] = x;
  NAME_comp_start(arg, res, iw, w, 0);
  return NAME_compensate_target(q_in, x + 2 * NAME_CMP_N, q_out, status);
}
"""

_HEADER = """/* NAME_compensate.h: generated by casadical export-c --compensate for @SOURCE@.
 *
 * int NAME_compensate(const double q_in[@N@], double q_out[@N@], int *status);
int NAME_compensate_target(const double q_seed[@N@], const double target[12], double q_out[@N@], int *status);
 *
 * q_in: a joint target of the nominal controller (rad for revolute joints, mm for prismatic), e.g. from
 * offline programming. Its intended pose is T_reg * FK_nominal(q_in) in the measurement frame;
 * q_out: the joints closest to q_in at which the calibrated robot reaches it (@WHAT@), by at most
 * @MAX_ITER@ bounded Gauss-Newton steps with the exact Jacobian; no heap allocation.
 * *status: 0 ok, 1 unreachable, 2 singular, 3 joint-limit (q_out is the last iterate; use it only if 0).
 * Returns the number of steps taken (@MAX_ITER@ when not converged).
 *
 * int NAME_compensate_target(const double q_seed[@N@], const double target[12], double q_out[@N@], int *status);
 *
 * The same for a Cartesian target in the measurement frame: target = x, y, z (mm), then the rotation
 * column by column (r11, r21, r31, r12, ...; matched only in a pose filter), seed q_seed.
 * Do not filter taught points: they already reach their spot on their own robot.
 *
 * Build: @BUILD@
 */
#ifndef NAME_COMPENSATE_H_INCLUDED
#define NAME_COMPENSATE_H_INCLUDED
#ifdef __cplusplus
extern "C" {
#endif

#define NAME_COMPENSATE_N_JOINTS @N@
int NAME_compensate(const double q_in[@N@], double q_out[@N@], int *status);
int NAME_compensate_target(const double q_seed[@N@], const double target[12], double q_out[@N@], int *status);

#ifdef __cplusplus
}
#endif
#endif
"""


def _sizes(funcs) -> dict[str, int]:
    fs = list(funcs.values())
    return {
        "SZ_ARG": max(f.sz_arg() for f in fs),
        "SZ_RES": max(f.sz_res() for f in fs),
        "SZ_IW": max(max(f.sz_iw() for f in fs), 1),
        "SZ_W": max(max(f.sz_w() for f in fs), 1),
    }


def _fill(text: str, prefix: str, subs: dict) -> str:
    for k, v in subs.items():
        text = text.replace(f"@{k}@", str(v))
    return text.replace("NAME", prefix)


def export_compensate_c(
    cal_model: RobotModel,
    nominal_model: RobotModel,
    out_dir: str | os.PathLike,
    prefix: str,
    tcp: Sequence[float] | None = None,
    poses: np.ndarray | None = None,
    inputs: Sequence = (),
) -> dict:
    """Write ``NAME_compensate.c`` and ``NAME_compensate.h`` into ``out_dir`` (one atomic set).

    Returns
    -------
    dict
        ``c``, ``h`` (paths), ``build`` (the compile command, run in ``out_dir``), ``compensator``
        (the :class:`~casadical.compensation.Compensator` whose T_reg is baked in) and ``pose``.
    """
    check_prefix(prefix)
    return _export(cp.Compensator(cal_model, nominal_model, tcp, None, poses), out_dir, prefix, inputs)


def _export(comp: cp.Compensator, out_dir, prefix: str, inputs: Sequence) -> dict:
    from .outputs import OutputSet

    cal_model = comp.cal
    n = comp.n
    pose = n >= 6 and comp.cal.has_orientation
    funcs = compensate_c_functions(comp, prefix, pose)
    lim = cp._limits(comp.cal)
    name = f"{prefix}_compensate"
    build = " ".join(compile_command([f"{name}.c"], f"lib{name}.so", shared=True))
    subs = {
        "N": n,
        "M": 6 if pose else 3,
        "MAX_ITER": cp.MAX_ITER,
        "TOL_STEP": repr(cp.TOL_STEP),
        "TOL_POS": repr(cp.TOL_POS_MM),
        "TOL_ROT": repr(cp.TOL_ROT_RAD),
        "POSE": int(pose),
        "UNCONV": repr(cp.UNCONVERGED_PIVOT),
        "SING": repr(cp.SINGULAR_PIVOT),
        "LOWER": ", ".join(map(_c_double, lim[:, 0])),
        "UPPER": ", ".join(map(_c_double, lim[:, 1])),
        "SOURCE": c_comment_text(cal_model.source),
        "BUILD": build,
        "WHAT": "pose" if pose else "position",
        **_sizes(funcs),
    }
    cg = ca.CodeGenerator(name, {"with_header": False, "casadi_real": "double", "casadi_int": "long long int"})
    for k in ("start", "step"):
        cg.add(funcs[k])
    with OutputSet(out_dir, command="export-c", inputs=inputs) as o:
        c_path = o.path(f"{name}.c")
        cg.generate(str(o.tmp) + os.sep)
        src = mark_unused_parameters(c_path.read_text())
        reg = "\n".join(" * " + "  ".join(f"{comp.T_reg[i, j]: .12f}" for j in range(4)) for i in range(4))
        head = (
            f"/* {name}.c: generated by casadical export-c --compensate; see {name}.h.\n"
            f" * T_reg (controller frame -> measurement frame, mm):\n{reg}\n */\n"
            f'#include "{name}.h"\n'
        )
        c_path.write_text(head + src + _fill(_WRAPPER, prefix, subs))
        o.write_text(f"{name}.h", _fill(_HEADER, prefix, subs))
    out = Path(out_dir)
    return {"c": out / f"{name}.c", "h": out / f"{name}.h", "build": build, "compensator": comp, "pose": pose}


class NativeCompensator:
    """The generated C loaded in this process: one target per call, for in-process use at C speed.

    ``NativeCompensator(comp)`` generates and builds ``NAME_compensate.c`` for the prepared
    :class:`~casadical.compensation.Compensator` (a few seconds, once) and calls it through ctypes.
    """

    def __init__(self, comp: cp.Compensator, prefix: str = "casadical"):
        import ctypes
        import tempfile

        from .codegen import build_c

        self._tmp = tempfile.TemporaryDirectory(prefix="casadical-compensate-")
        d = Path(self._tmp.name) / "c"
        r = export_compensate_c_for(comp, d, prefix)
        so = build_c([r["c"]], d / f"lib{prefix}_compensate.so", shared=True)
        self.lib = ctypes.CDLL(str(so))
        P = ctypes.POINTER(ctypes.c_double)
        self._target = getattr(self.lib, f"{prefix}_compensate_target")
        self._target.argtypes = [P, P, P, ctypes.POINTER(ctypes.c_int)]
        self._joint = getattr(self.lib, f"{prefix}_compensate")
        self._joint.argtypes = [P, P, ctypes.POINTER(ctypes.c_int)]
        self.n, self.pose = comp.n, r["pose"]
        # buffers and their pointers made once: a call then costs the C time plus ~1 µs of ctypes
        self._q, self._seed, self._tg = np.zeros(comp.n), np.zeros(comp.n), np.zeros(12)
        self._st = ctypes.c_int(0)
        self._args = [a.ctypes.data_as(P) for a in (self._seed, self._tg, self._q)] + [ctypes.byref(self._st)]

    def solve(self, q_seed: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, str, int]:
        """``(q, status, iterations)`` for one seed (n,) and target pose (4, 4) or 12-vector (p; R column-major)."""
        self._seed[:] = q_seed
        t = np.asarray(target)
        if t.shape == (4, 4):
            self._tg[:3] = t[:3, 3]
            self._tg[3:] = t[:3, :3].T.ravel()
        else:
            self._tg[:] = t
        it = self._target(*self._args)
        return self._q.copy(), _STATUS_NAMES[self._st.value], int(it)


_STATUS_NAMES = {v: k for k, v in STATUS_CODES.items()}


def export_compensate_c_for(comp: cp.Compensator, out_dir, prefix: str, inputs: Sequence = ()) -> dict:
    """:func:`export_compensate_c` for an already prepared Compensator (its models, TCP and T_reg)."""
    return _export(comp, out_dir, prefix, inputs)
