"""The parameter table: one :class:`Spec` per parameter, the checks generated from it, and its text form."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from jaxguide.params.model import ParameterError, Params, clearance, in_tilt_polygon_margin

# ----------------------------------------------------------------------------------------------
# the parameter table
#
# Every check is generated from a Spec: its ``kind`` fixes the type test, its ``bound`` (an
# interval in the notation the table prints: "> 0", ">= 1", "(0, 1]", "(0, pi/2)") the range
# test, ``shape`` / ``choices`` / ``pred`` the rest.  Conditions between fields are in CROSS.

_KINDS = ("float", "int", "intleaf", "bool", "array")
_TYPE_TEXT = {
    "float": "a real number (int or float; not bool, str or complex)",
    "int": "an integer (Python or NumPy int; not bool, float or str)",
    "intleaf": "an integer-valued number or array (int, or a float equal to an integer; not bool or str)",
    "bool": "True or False (a bool; not an int or str)",
    "array": "a real array",
}


def _num(s: str) -> float:
    s = s.strip()
    if s == "pi":
        return math.pi
    if s == "pi/2":
        return math.pi / 2
    return float(s)


def _parse_bound(b: str):
    """(lo, lo_closed, hi, hi_closed) of an interval string; None for an open side."""
    b = b.strip()
    if not b:
        return None
    for op in (">=", ">", "<=", "<"):
        if b.startswith(op):
            x = _num(b[len(op):])
            return (x, op == ">=", None, False) if op[0] == ">" else (None, False, x, op == "<=")
    if b[0] in "([" and b[-1] in ")]":
        lo, hi = b[1:-1].split(",")
        return (_num(lo), b[0] == "[", _num(hi), b[-1] == "]")
    raise AssertionError(f"bad bound {b!r}")  # pragma: no cover - a typo in SPECS


@dataclass(frozen=True)
class Spec:
    """One parameter: where it lives, what it means, its unit, type and range.

    ``kind``: "float" (a real scalar leaf; batched arrays are checked elementwise), "int" (a
    static Python int), "intleaf" (an integer-valued leaf, mu4), "bool" (a static switch) or
    "array" (a real array leaf of exactly ``shape``).  ``bound`` is the elementwise interval,
    ``choices`` the allowed ints, ``pred`` a structural test described by ``text``; ``also``
    names the conditions on other fields (checked by :data:`CROSS`).
    """

    name: str
    group: str  # "vehicle" or "guidance"
    meaning: str
    unit: str
    kind: str
    bound: str = ""
    shape: tuple = ()
    choices: tuple = ()
    pred: Callable[[Any], bool] | None = None
    text: str = ""
    also: str = ""
    note: str = ""

    @property
    def range(self) -> str:
        """The allowed range as the table prints it."""
        if self.kind == "bool":
            r = "True or False"
        elif self.choices:
            r = ", ".join(str(c) for c in self.choices[:-1]) + f" or {self.choices[-1]}"
        elif self.text:
            r = self.text
        elif self.kind in ("int", "intleaf"):
            r = f"integer {self.bound}"
        elif self.kind == "array":
            r = f"{int(np.prod(self.shape))} values {self.bound}".rstrip()
        else:
            r = self.bound
        return f"{r}, {self.also}" if self.also else r

    def check(self, x) -> bool:
        """True iff the concrete value x passes the type and range tests of this spec."""
        return _field_problem(self, x) is None


def _field_problem(s: Spec, x) -> str | None:
    """None if x is a valid value of spec s, else what is wrong ("type" or "range" text)."""
    if s.kind == "bool":
        return None if isinstance(x, (bool, np.bool_)) else "type"
    if s.kind == "int":
        if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)):
            return "type"
        a = np.asarray(x, dtype=np.float64)
    else:
        if isinstance(x, (str, bytes)):
            return "type"
        try:
            raw = np.asarray(x)
        except Exception:  # noqa: BLE001 - an object NumPy cannot read is a malformed value
            return "type"
        if raw.dtype.kind not in "iuf":  # bool, str, object, complex
            return "type"
        if s.kind == "array" and raw.shape != s.shape:
            return "type"
        a = raw.astype(np.float64)
        if not np.all(np.isfinite(a)):
            return "nonfinite"
        if s.kind == "intleaf" and not np.all(a == np.round(a)):
            return "type"
    b = _parse_bound(s.bound)
    if b is not None:
        lo, lo_c, hi, hi_c = b
        if lo is not None and not np.all(a >= lo if lo_c else a > lo):
            return "range"
        if hi is not None and not np.all(a <= hi if hi_c else a < hi):
            return "range"
    if s.choices and int(a) not in s.choices:
        return "range"
    if s.pred is not None:
        try:
            if not bool(s.pred(a)):
                return "range"
        except Exception:  # noqa: BLE001 - a test that cannot run means a malformed value
            return "range"
    return None


def _short(x) -> str:
    if isinstance(x, (np.ndarray, jax.Array)) and np.size(x) > 1:
        return np.array2string(np.asarray(x), precision=4, separator=",", threshold=12).replace("\n", "")
    return repr(x.item() if isinstance(x, (np.ndarray, np.generic, jax.Array)) and np.size(x) == 1 else x)


def _sym_pd(M):
    M = np.asarray(M, float)
    return np.allclose(M, M.T) and np.all(np.linalg.eigvalsh(0.5 * (M + M.T)) > 0)


def _sym_psd(M):
    M = np.asarray(M, float)
    return np.allclose(M, M.T) and np.all(np.linalg.eigvalsh(0.5 * (M + M.T)) >= -1e-12)


def _hurwitz(coeffs_low_to_high):
    # x^(n) = sum_k a_k x^(k)  ->  s^n - a_{n-1} s^{n-1} - ... - a_0
    poly = np.concatenate([[1.0], -np.asarray(coeffs_low_to_high, float)[::-1]])
    return bool(np.all(np.real(np.roots(poly)) < 0))


def _f(name, group, meaning, unit, bound, note="", also=""):
    return Spec(name, group, meaning, unit, "float", bound, note=note, also=also)


def _i(name, meaning, bound, note="", also="", choices=()):
    return Spec(name, G, meaning, "-", "int", bound, choices=choices, note=note, also=also)


def _b(name, meaning, note=""):
    return Spec(name, G, meaning, "-", "bool", note=note)


def _a(name, group, meaning, unit, shape, bound="", pred=None, text="", note=""):
    return Spec(name, group, meaning, unit, "array", bound, shape=shape, pred=pred, text=text, note=note)


V, G = "vehicle", "guidance"
SPECS: tuple[Spec, ...] = (
    _f("m", V, "mass", "kg", "> 0"),
    _f("g", V, "gravitational acceleration", "m/s^2", "> 0"),
    _a("inertia", V, "diagonal of the inertia matrix", "kg m^2", (3,), "> 0"),
    _f("arm", V, "arm length l (rotor distance from barycentre)", "m", "> 0"),
    _f("c_T", V, "propeller drag coefficient", "m", "> 0"),
    _f("T_min", V, "minimum rotor thrust", "N", "> 0", also="4 T_min < m g"),
    _f("T_max", V, "maximum rotor thrust", "N", "> 0", also="> T_min, 4 T_max > m g"),
    _f("phi_max", V, "roll limit", "rad", "(0, pi/2)"),
    _f("theta_max", V, "pitch limit", "rad", "(0, pi/2)"),
    _f("radius", V, "radius of the UAV's bounding sphere", "m", "> 0"),
    _f("mu1", G, "explored-ratio threshold of partitions", "-", "(0, 1)", "chapter 0.90"),
    _f("mu2", G, "goal blend (3.1): 1 nearest, 0 largest", "-", "[0, 1]", "choice 0.5"),
    _f("mu3", G, "minimum half-edge of a dividing child", "m", "> 0", "chapter 1.00", also="> voxel / 2"),
    Spec("mu4", G, "explored voxels for a child to divide", "voxels", "intleaf", ">= 1", note="chapter 16"),
    _f("mu5", G, "obstacle ratio for a child to divide", "-", "[0, 1)", "chapter 0.28"),
    _f("mu6", G, "start of the kappa band (3.5)", "m", "> 0", "tactical 0.8, reckless 0.6"),
    _f("mu7", G, "end of the kappa band (3.5)", "m", "> 0", "tactical 1.6, reckless 1.4", also="> mu6"),
    _f("mu8", G, "minimum of kappa", "-", "[0, 1)", "tactical 0.45, reckless 0.75"),
    _i("n_az", "azimuth pyramid count (mu9 = pi / n_az)", ">= 3", "choice 8", also="n_az n_el <= 64"),
    _i("n_el", "elevation pyramid count (mu10 = pi / (2 n_el))", ">= 2", "choice 4", also="n_az n_el <= 64"),
    _f("mu11", G, "parent-ellipsoid shrink", "-", "> 1", "choice 1.1"),
    _f("mu12", G, "O_c inflation (3.33)", "-", "> 0", "choice 0.1"),
    _f("mu13", G, "waypoint-tracking share (3.40): 1 reckless", "-", "(0, 1]", "reckless 1, tactical 0.6 (choice)"),
    _f("mu14", G, "f_sat scale: pull fades beyond 1/mu14", "1/m", "> 0", "choice 0.5"),
    _f("mu15", G, "sheltered distance (3.47a)", "m", "> 0", "choice 0.8"),
    _f("mu16", G, "exposed distance (3.47a)", "m", "> 0", "choice 1.6", also="> mu15"),
    _f("mu17", G, "terminal acceleration when exposed", "m/s^2", ">= 0", "choice 0.5", also="inside the tilt polygon"),
    _f("mu18", G, "direction blend of the terminal acceleration (3.47b)", "-", "[0, 1]", "choice 0.5"),
    _a("R_r", G, "position weight R~_r (3.38a)", "1/m^2", (3, 3), text="symmetric 3x3"),
    _a("R_rl", G, "cross weight R~_rl (3.38a)", "-", (3, 4), text="3x4"),
    _a("R_l", G, "input weight R_l (3.38a)", "s^8/m^2", (4, 4), pred=_sym_pd, text="symmetric positive definite 4x4"),
    _f("q_psi", G, "yaw weight", "1/rad^2", "> 0", "choice 0.5"),
    _a("q_r", G, "linear position weight q~_r", "1/m", (3,), text="3 values"),
    _a("q_l", G, "linear input weight q~_l", "-", (4,), text="4 values"),
    _a("R_rf", G, "terminal position weight R_rf (3.38b)", "1/m^2", (3, 3), pred=_sym_psd, text="symmetric PSD 3x3"),
    _f("nu_dis", G, "discount factor of later segments", "-", "(0, 1)", "choice 0.9"),
    _i("nu_s", "path stride (waypoints in the horizon)", ">= 1"),
    _i("n_t", "MPC steps per segment", ">= 1"),
    _f("dT", G, "MPC sample time", "s", "> 0", "choice 0.05"),
    _a("hurwitz_r", G, "gains [A_r0..A_r3] of (3.18)", "-", (4,), pred=_hurwitz, text="Hurwitz polynomial",
       note="poles at -2 (x4)"),
    _a("hurwitz_psi", G, "gains [A_psi0, A_psi1] of (3.18)", "-", (2,), pred=_hurwitz, text="Hurwitz polynomial",
       note="poles at -2 (x2)"),
    _f("eps", G, "epsilon of (3.12) for vertical segments", "-", "> 0"),
    _f("psi_max", G, "yaw bound about psi_f (3.34)", "rad", "(0, pi]"),
    _f("v_bar", G, "minimum speed in the Bubble Bath radius", "m/s", "> 0"),
    _f("v_cap", G, "maximum speed in the Bubble Bath radius", "m/s", "> 0", also=">= v_bar"),
    _f("nominal_speed", G, "nominal cruise speed of the trajectory stage (and the corridor benchmark)", "m/s",
       "> 0", "choice 0.4: 0.2 m per MPC segment", also="<= v_cap"),
    _f("fov_h", G, "camera horizontal field of view (full)", "rad", "(0, pi)"),
    _f("fov_v", G, "camera vertical field of view (full)", "rad", "(0, pi)"),
    _f("cam_range", G, "camera range", "m", "> 0"),
    _i("cam_n_h", "camera rays across fov_h per frame (simulated camera)", ">= 2", "choice 24"),
    _i("cam_n_v", "camera rays across fov_v per frame (simulated camera)", ">= 2", "choice 18"),
    _f("cam_rate", G, "camera frame rate (simulated camera)", "Hz", "> 0", "choice 4"),
    _f("sensing_radius", G, "sensing radius (polytope offsets where a pyramid is empty)", "m", "> 0",
       also="> radius"),
    _f("voxel", G, "scenario voxel edge", "m", "> 0"),
    _f("extra_clearance", G, "optional extra planner clearance", "m", ">= 0"),
    _f("safety_radius_factor", G, "all-around H radius in margins", "-", ">= 0"),
    _i("K_H", "maximum points kept in H", ">= 1"),
    _i("connectivity", "planner neighbourhood", "", choices=(6, 18, 26)),
    _f("r_danger", G, "danger cylinder radius (Alg. 3.3)", "m", "> 0"),
    _f("h_danger", G, "danger cylinder semi-height (Alg. 3.3)", "m", "> 0"),
    _f("cone_height", G, "blind cone height (Alg. 3.3)", "m", "> 0", "choice 5.0 = camera range"),
    _f("M", G, "vertical bias of (3.6)", "-", ">= 1"),
    _f("M1", G, "one-sided vertical bias of (3.6)", "-", "> 1"),
    _i("n_rays", "rays cast from C_origins", ">= 1"),
    _f("terminal_penalty", G, "exact L1 penalty of the soft terminal conditions", "-", "> 0"),
    _f("terminal_tol", G, "slack above which the terminal is reported softened", "-", "> 0"),
    _f("elastic_penalty", G, "elastic-slack penalty", "-", "> 0"),
    _f("infeas_tol", G, "elastic slack above which the QP is primal infeasible", "-", "> 0"),
    _i("tilt_sides", "sides of the inner tilt polygon", ">= 3"),
    _f("thrust_reserve", G, "thrust reserve Delta for the moments", "N", ">= 0"),
    _f("clip_floor", G, "floor of each normalized g_barrier factor", "-", "(0, 1)"),
    _b("hard_terminal", "terminal conditions as hard equalities (else exact L1 penalty)"),
    _b("barrier_weighting", "divide the stage cost by g_barrier (3.44)"),
    _b("attitude_constraints", "tilt-polygon and thrust rows in the QP"),
    _b("erratum15_strict", "erratum 15 with the factor 2 on R~_rl R_l^-1 R~_rl^T"),
    _i("n_infeas", "consecutive not-ok MPC steps (status.ok False) that end a rollout", ">= 1"),
    _f("eps_att", G, "attitude margin to pi/2 that ends a rollout", "rad", "(0, pi/2)"),
)
SPEC_BY_NAME = {s.name: s for s in SPECS}
assert all(s.kind in _KINDS for s in SPECS)


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _get(p: Params, name: str):
    s = SPEC_BY_NAME[name]
    return getattr(p.vehicle if s.group == V else p.guidance, name)


def check_value(name: str, x, where: str = "validate"):
    """Check one concrete value of parameter ``name`` against its Spec; returns x.

    A traced value (inside jit / vmap) is skipped.  Raises :class:`ParameterError` naming the
    entry point ``where``, the parameter, its value and its allowed type and range.
    """
    s = SPEC_BY_NAME[name]
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x)):
        return x
    why = _field_problem(s, x)
    if why is None:
        return x
    shape = f" of shape {s.shape}" if s.kind == "array" else ""
    head = f"{where}: parameter {name} ({s.meaning}) = {_short(x)}"
    if why == "type":
        msg = f"{head} must be {_TYPE_TEXT[s.kind]}{shape}; range {s.range} [{s.unit}]"
    elif why == "nonfinite":
        msg = f"{head} is not finite; range {s.range} [{s.unit}]"
    else:
        msg = f"{head} is outside its range {s.range} [{s.unit}]"
    raise ParameterError(msg, name=name, value=x, where=where)


@dataclass(frozen=True)
class Cross:
    """A condition between parameters, checked when every one of ``names`` is checked and concrete."""

    names: tuple
    ok: Callable[[Params], bool]
    message: Callable[[Params], str]


def _fl(p, name):
    return np.asarray(_get(p, name), dtype=float)


def _hover_ok(p):
    m, g, lo, hi = (_fl(p, n) for n in ("m", "g", "T_min", "T_max"))
    return np.all(4 * hi > m * g) and np.all(4 * lo < m * g)


def _schur_ok(p):
    g = p.guidance
    R_r, R_rl, R_l = (np.asarray(a, float) for a in (g.R_r, g.R_rl, g.R_l))
    k = 2.0 if g.erratum15_strict else 1.0
    return _sym_pd(R_r - k * R_rl @ np.linalg.solve(R_l, R_rl.T)) and _sym_pd(R_r)


_TILT = ("mu17", "m", "g", "T_min", "T_max", "phi_max", "theta_max", "thrust_reserve", "tilt_sides")


def _mu17_ok(p):
    # batched scalars (vmap sweeps): every member must pass
    shape = np.broadcast_shapes(*(np.shape(_get(p, n)) for n in _TILT[:-1]))
    dirs = _sphere_dirs(2000)
    for i in np.ndindex(shape):
        kw = {n: np.broadcast_to(_fl(p, n), shape)[i].item() for n in _TILT[:-1]}
        q = p.replace(**kw)
        if np.any(in_tilt_polygon_margin(q, kw["mu17"] * dirs) < 0):
            return False
    return True


def _gt(a, b):
    return Cross((a, b), lambda p: bool(np.all(_fl(p, a) > _fl(p, b))),
                 lambda p: f"parameter {a} = {_short(_get(p, a))} must exceed {b} = {_short(_get(p, b))} "
                           f"(range {a} > {b})")


CROSS: tuple[Cross, ...] = (
    Cross(("n_az", "n_el"), lambda p: p.guidance.n_az * p.guidance.n_el <= 64,
          lambda p: f"n_az * n_el = {p.guidance.n_az * p.guidance.n_el} exceeds 64 planes (range: n_az n_el <= 64)"),
    _gt("T_max", "T_min"),
    Cross(("m", "g", "T_min", "T_max"), _hover_ok,
          lambda p: "hover thrust m g must lie in (4 T_min, 4 T_max)"),
    _gt("mu7", "mu6"),
    _gt("mu16", "mu15"),
    Cross(("mu3", "voxel"), lambda p: bool(np.all(_fl(p, "mu3") > 0.5 * _fl(p, "voxel"))),
          lambda p: f"parameter mu3 = {_short(p.guidance.mu3)} must exceed voxel / 2 = "
                    f"{_short(0.5 * _fl(p, 'voxel'))} m"),
    Cross(("v_bar", "v_cap"), lambda p: bool(np.all(_fl(p, "v_cap") >= _fl(p, "v_bar"))),
          lambda p: f"parameter v_cap = {_short(p.guidance.v_cap)} must be >= v_bar = {_short(p.guidance.v_bar)}"),
    # the trajectory stage's cruise speed stays within the speed the Bubble Bath radius is sized for
    Cross(("nominal_speed", "v_cap"), lambda p: bool(np.all(_fl(p, "nominal_speed") <= _fl(p, "v_cap"))),
          lambda p: f"parameter nominal_speed = {_short(p.guidance.nominal_speed)} must be <= v_cap = "
                    f"{_short(p.guidance.v_cap)} m/s (range nominal_speed <= v_cap)"),
    _gt("sensing_radius", "radius"),
    # erratum 15: R_l > 0 and the Schur complement R~_r - R~_rl R_l^-1 R~_rl^T > 0 (factor 2 if strict)
    Cross(("R_r", "R_rl", "R_l", "erratum15_strict"), _schur_ok,
          lambda p: "weights R_r, R_rl, R_l violate erratum 15: need R_l > 0 and R_r - R_rl R_l^-1 R_rl^T > 0"),
    # mu17 inside the tilt polygon and thrust bounds for every direction
    Cross(_TILT, _mu17_ok,
          lambda p: f"parameter mu17 = {_short(p.guidance.mu17)} m/s^2 leaves the tilt polygon / thrust bounds in "
                    f"some direction (range: 0 <= mu17 <= {max_mu17(p):.3f} for these vehicle limits)"),
)


def check(p: Params, fields=None, where: str = "validate") -> Params:
    """Check the named parameters (all when ``fields`` is None) against :data:`SPECS` and :data:`CROSS`.

    Every public entry calls this for the fields it consumes.  Per field: the type (bool fields
    real bools; int fields real ints, not bool / float / str; float fields real numbers, not bool
    / str), integrality, finiteness and range; then every cross condition whose fields are all
    among those checked.  Concrete values are checked; traced values (inside jit / vmap) are
    skipped, so validate at the API boundary, before jit.

    Args:
        p: :class:`Params`.
        fields: parameter names (an iterable of str), or None for all.
        where: the calling entry point, named in the error.

    Returns:
        p unchanged.

    Raises:
        ParameterError: naming ``where``, the first offending parameter, its value and its
            allowed type and range.
    """
    if not isinstance(p, Params):
        raise ParameterError(f"{where}: params must be jaxguide.Params, got {type(p).__name__}", name="params",
                             value=p, where=where)
    names = [s.name for s in SPECS] if fields is None else list(fields)
    unknown = [n for n in names if n not in SPEC_BY_NAME]
    if unknown:
        raise KeyError(f"no such parameter(s) {unknown}")  # a programming error, not a bad value
    for n in names:
        check_value(n, _get(p, n), where)
    chosen = set(names)
    for c in CROSS:
        if not chosen.issuperset(c.names):
            continue
        if not all(_is_concrete(leaf) for n in c.names for leaf in jax.tree_util.tree_leaves(_get(p, n))):
            continue
        if not c.ok(p):
            raise ParameterError(f"{where}: {c.message(p)}", name=c.names[0], value=_get(p, c.names[0]), where=where)
    return p


def check_batch(p: Params, batch: int, where: str = "validate") -> Params:
    """:func:`check` on every member of a parameter batch (every leaf with a leading axis ``batch``).

    Member 0 is checked in full; the other members only on the fields that vary across the batch
    and the cross conditions that involve them (the rest equal member 0's, already checked), so a
    sweep over a few parameters pays for those few.  A field varies when any member differs from
    member 0 (NaN counts as differing, so it is checked and named).  The error names the member.

    Raises:
        ParameterError: ``"{where} (member b): ..."`` for the first offending member b.
    """
    if not isinstance(p, Params):
        raise ParameterError(f"{where}: params must be jaxguide.Params, got {type(p).__name__}", name="params",
                             value=p, where=where)
    for path, leaf in jax.tree_util.tree_leaves_with_path(p):
        if np.shape(leaf)[:1] != (batch,):
            raise ParameterError(f"{where}: every parameter of a batch needs a leading axis of {batch}; "
                                 f"params{jax.tree_util.keystr(path)} has shape {np.shape(leaf)}", name="params",
                                 value=np.shape(leaf), where=where)
    member = lambda b: jax.tree_util.tree_map(lambda a: a[b], p)  # noqa: E731
    check(member(0), None, f"{where} (member 0)")
    varying = set()
    for s in SPECS:
        leaves = jax.tree_util.tree_leaves(_get(p, s.name))
        if not all(_is_concrete(a) for a in leaves):
            continue  # traced: nothing to check here (as in check)
        # a field without the batch axis is static (pytree metadata), shared by every member
        if any(np.ndim(a) and not np.all(np.asarray(a) == np.asarray(a)[:1]) for a in leaves):
            varying.add(s.name)
    if not varying:
        return p
    fields = set(varying)
    for c in CROSS:
        if varying.intersection(c.names):
            fields.update(c.names)
    names = [s.name for s in SPECS if s.name in fields]  # table order: the first offending field is named
    for b in range(1, batch):
        check(member(b), names, f"{where} (member {b})")
    return p


def validate(p: Params) -> Params:
    """Check every concrete parameter against :data:`SPECS` and the cross conditions :data:`CROSS`.

    ``check(p)`` with ``where = "validate"``.

    Raises:
        ParameterError: naming the first offending parameter and its allowed range.
    Traced values (inside jit/vmap) are skipped: validate at the API boundary.
    """
    return check(p, None, "validate")


def _sphere_dirs(n):
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    t = np.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z * z)
    d = np.stack([r * np.cos(t), r * np.sin(t), z], -1)
    return np.concatenate([d, [[0, 0, 1.0], [0, 0, -1.0]]])


def max_mu17(p: Params) -> float:
    """Largest mu17 inside the tilt polygon and thrust bounds for every direction (bisection)."""
    dirs = _sphere_dirs(2000)
    lo, hi = 0.0, 50.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.all(in_tilt_polygon_margin(p, mid * dirs) >= 0) else (lo, mid)
    return lo


def table(p: Params) -> str:
    """The parameter table (name, value, unit, range, meaning) as text."""
    rows = [("name", "value", "unit", "range", "meaning")]
    for s in SPECS:
        obj = p.vehicle if s.group == V else p.guidance
        x = np.asarray(getattr(obj, s.name))
        if x.ndim == 2 and x.shape[0] == x.shape[1] and np.allclose(x, np.diag(np.diag(x))):
            val = "diag" + np.array2string(np.diag(x), precision=4, separator=",")
        else:
            val = np.array2string(x, precision=4, separator=",", max_line_width=200).replace("\n", "")
        if len(val) > 36:
            val = val[:33] + "..."
        rows.append((s.name, val, s.unit, s.range, s.meaning + (f" [{s.note}]" if s.note else "")))
    g = p.guidance
    rows.append(("mu9", f"{g.mu9:.4f}", "rad", "pi / n_az", "azimuth half-width of the pyramids"))
    rows.append(("mu10", f"{g.mu10:.4f}", "rad", "pi / (2 n_el)", "elevation half-width of the pyramids"))
    rows.append(
        ("clearance", f"{clearance(p):.4f}", "m", "derived", "planner clearance max(margin/cos(alpha_max), extra)")
    )
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(r[i].ljust(w[i]) for i in range(4)) + "  " + r[4] for r in rows]
    lines.insert(1, "-" * (sum(w) + 8 + 20))
    return "\n".join(lines)
