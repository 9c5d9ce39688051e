"""Parameters: the vehicle and the guidance system's user parameters, as frozen pytrees.

Tunable floats are pytree *leaves* (``jax.grad`` and ``vmap`` reach them); counts that fix a
shape and mode switches are *static* fields.  ``mu4`` is an integer-valued array leaf (vmapped,
not differentiated).  :data:`SPECS` is the one place that lists every parameter with its
meaning, unit, allowed range and default; :func:`validate` checks concrete values against it
and raises :class:`ParameterError` naming the parameter and its range.

Defaults are the chapter's values where it gives them ((mu1, mu3, mu4, mu5) = (0.90, 1.00 m, 16,
0.28); (mu6, mu7, mu8) tactical (0.8 m, 1.6 m, 0.45), reckless (0.6 m, 1.4 m, 0.75), erratum 14;
mu13 = 1 for reckless) and documented choices elsewhere (see each spec's ``note``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import jax
import numpy as np

from jaxguide.pyramids import alpha_max


class ParameterError(ValueError):
    """A parameter is outside its documented range (the message names it and the range)."""


def _static(default):
    return field(default=default, metadata={"static": True})


def _arr(x, dtype=np.float64):
    a = np.array(x, dtype=dtype)
    a.setflags(write=False)
    return a


def _register(cls):
    data = [f.name for f in fields(cls) if not f.metadata.get("static")]
    meta = [f.name for f in fields(cls) if f.metadata.get("static")]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


@_register
@dataclass(frozen=True)
class Vehicle:
    """Quadcopter physical parameters (SI units).

    Default: a small "+" quadcopter of the Skydio-X2 class: 1.3 kg, arm 0.23 m, c_T 0.02 m,
    per-rotor thrust in [0.4, 13] N (hover 3.19 N, thrust-to-weight 4.1).  Inertia
    diag(0.0123, 0.0123, 0.0224) kg m^2: a 1.3 kg airframe whose mass is 60% in a 0.16 m hub and
    40% in four motors at 0.23 m (I_xx = 0.4 m l^2 / 2 + hub), I_zz ~ I_xx + I_yy - hub share.
    """

    m: Any = 1.3  #: mass, kg
    g: Any = 9.81  #: gravitational acceleration, m/s^2
    inertia: Any = dataclasses.field(default_factory=lambda: _arr([0.0123, 0.0123, 0.0224]))  #: kg m^2
    arm: Any = 0.23  #: propeller distance l from the barycentre, m
    c_T: Any = 0.02  #: propeller drag coefficient (yaw torque per newton of thrust), m
    T_min: Any = 0.4  #: minimum per-rotor thrust, N
    T_max: Any = 13.0  #: maximum per-rotor thrust, N
    phi_max: Any = 0.6  #: roll limit, rad
    theta_max: Any = 0.6  #: pitch limit, rad
    radius: Any = 0.3  #: radius of the sphere that bounds the UAV's body, m


@_register
@dataclass(frozen=True)
class Guidance:
    """User parameters mu1..mu18 and the MPC, camera, planner and QP settings (see SPECS)."""

    # goal selection (Algorithms 3.1, 3.2)
    mu1: Any = 0.90
    mu2: Any = 0.5
    mu3: Any = 1.00
    mu4: Any = dataclasses.field(default_factory=lambda: _arr(16, np.int32))
    mu5: Any = 0.28
    # path planning (3.5)
    mu6: Any = 0.8
    mu7: Any = 1.6
    mu8: Any = 0.45
    # collision sets
    n_az: int = _static(8)
    n_el: int = _static(4)
    mu11: Any = 1.1
    mu12: Any = 0.1
    # cost (3.40) and boundary conditions (3.47)
    mu13: Any = 0.6
    mu14: Any = 0.5
    mu15: Any = 0.8
    mu16: Any = 1.6
    mu17: Any = 0.5
    mu18: Any = 0.5
    # MPC weights (3.38)
    R_r: Any = dataclasses.field(default_factory=lambda: _arr(np.eye(3) * 1.0))
    R_rl: Any = dataclasses.field(default_factory=lambda: _arr(np.zeros((3, 4))))
    R_l: Any = dataclasses.field(default_factory=lambda: _arr(np.eye(4) * 1e-2))
    q_psi: Any = 0.5
    q_r: Any = dataclasses.field(default_factory=lambda: _arr(np.zeros(3)))
    q_l: Any = dataclasses.field(default_factory=lambda: _arr(np.zeros(4)))
    R_rf: Any = dataclasses.field(default_factory=lambda: _arr(np.eye(3) * 10.0))
    nu_dis: Any = 0.9
    nu_s: int = _static(4)
    n_t: int = _static(10)
    dT: Any = 0.05
    # Hurwitz gains of (3.18): [A_r0, A_r1, A_r2, A_r3] (same on x, y, z) and [A_psi0, A_psi1]
    hurwitz_r: Any = dataclasses.field(default_factory=lambda: _arr([-16.0, -32.0, -24.0, -8.0]))
    hurwitz_psi: Any = dataclasses.field(default_factory=lambda: _arr([-4.0, -4.0]))
    # final attitude (3.12), yaw bound (3.34), Bubble Bath radius (erratum 16)
    eps: Any = 1e-3
    psi_max: Any = math.pi / 2
    v_bar: Any = 0.3
    v_cap: Any = 2.0
    nominal_speed: Any = 0.4
    # camera and sensing
    fov_h: Any = math.radians(90.0)
    fov_v: Any = math.radians(70.0)
    cam_range: Any = 5.0
    sensing_radius: Any = 5.0
    voxel: Any = 0.2
    extra_clearance: Any = 0.0
    safety_radius_factor: Any = 2.0
    K_H: int = _static(512)
    connectivity: int = _static(26)
    # Algorithm 3.3
    r_danger: Any = 1.5
    h_danger: Any = 2.0
    cone_height: Any = 5.0  # = cam_range: the blind cone reaches as far as the camera (Fig. 3.12: 3.2 m above)
    M: Any = 100.0
    M1: Any = 100.0
    n_rays: int = _static(16)
    # the QP's own
    terminal_penalty: Any = 1e3
    terminal_tol: Any = 1e-3
    elastic_penalty: Any = 1e4
    infeas_tol: Any = 1e-4
    tilt_sides: int = _static(8)
    thrust_reserve: Any = 1.0
    clip_floor: Any = 1e-3
    hard_terminal: bool = _static(False)
    barrier_weighting: bool = _static(True)
    attitude_constraints: bool = _static(True)
    erratum15_strict: bool = _static(False)
    # rollout
    n_infeas: int = _static(5)
    eps_att: Any = 0.05

    @property
    def mu9(self) -> float:
        """Azimuth half-width of the pyramids, pi / n_az (rad)."""
        return math.pi / self.n_az

    @property
    def mu10(self) -> float:
        """Elevation half-width of the pyramids, pi / (2 n_el) (rad)."""
        return math.pi / (2 * self.n_el)

    @property
    def horizon(self) -> int:
        """Maximum number of MPC stages N_max = n_t nu_s."""
        return self.n_t * self.nu_s


@_register
@dataclass(frozen=True)
class Params:
    """Everything a guidance computation needs: ``Params(vehicle, guidance)``."""

    vehicle: Vehicle = dataclasses.field(default_factory=Vehicle)
    guidance: Guidance = dataclasses.field(default_factory=Guidance)

    def replace(self, **kw) -> Params:
        """Return a copy with fields of ``vehicle`` or ``guidance`` replaced by name."""
        vkw = {k: v for k, v in kw.items() if k in _VEHICLE_NAMES}
        gkw = {k: v for k, v in kw.items() if k in _GUIDANCE_NAMES}
        bad = set(kw) - set(vkw) - set(gkw)
        if bad:
            raise ParameterError(f"unknown parameter(s) {sorted(bad)}")
        return Params(replace(self.vehicle, **vkw), replace(self.guidance, **gkw))


_VEHICLE_NAMES = {f.name for f in fields(Vehicle)}
_GUIDANCE_NAMES = {f.name for f in fields(Guidance)}


# ----------------------------------------------------------------------------------------------
# derived quantities


def margin(p: Params):
    """UAV radius + voxel half-diagonal (m): how far voxel centres must stay from the centre."""
    return p.vehicle.radius + 0.5 * math.sqrt(3.0) * p.guidance.voxel


def clearance(p: Params) -> float:
    """Planner clearance (m): max(margin / cos(alpha_max), extra clearance) (SPEC, Path planning).

    Every graph voxel is farther than this from O, so the Bubble Bath polytope built there
    strictly contains the UAV centre.
    """
    g = p.guidance
    derived = float(margin(p)) / math.cos(alpha_max(g.n_az, g.n_el))
    return max(derived, float(g.extra_clearance))


def tilt_angle(p: Params):
    """beta = min(phi_max, theta_max), the half-angle of the tilt cone on r'' (SPEC)."""
    return min(float(p.vehicle.phi_max), float(p.vehicle.theta_max))


def in_tilt_polygon_margin(p: Params, a: np.ndarray) -> np.ndarray:
    """Signed margins (>= 0 inside) of accelerations a[..., 3] for the tilt polygon and thrust bounds.

    Polygon: the regular ``tilt_sides``-gon inscribed in ||a_xy|| <= tan(beta) (a_z + g), with a
    vertex on +x; thrust: 4 T_min + Delta <= m (a_z + g) <= (4 T_max - Delta) cos(beta).
    """
    v, g = p.vehicle, p.guidance
    beta = tilt_angle(p)
    n = g.tilt_sides
    ang = (2 * np.arange(n) + 1) * np.pi / n
    normals = np.stack([np.cos(ang), np.sin(ang)], -1)  # facet normals
    a = np.asarray(a, float)
    s = a[..., 2] + float(v.g)
    poly = np.tan(beta) * math.cos(math.pi / n) * s[..., None] - a[..., :2] @ normals.T
    lo = float(v.m) * s - (4 * float(v.T_min) + float(g.thrust_reserve))
    hi = (4 * float(v.T_max) - float(g.thrust_reserve)) * math.cos(beta) - float(v.m) * s
    return np.concatenate([poly, lo[..., None], hi[..., None]], -1)


# ----------------------------------------------------------------------------------------------
# the parameter table


@dataclass(frozen=True)
class Spec:
    """One parameter: where it lives, what it means, its unit, its range and a check."""

    name: str
    group: str  # "vehicle" or "guidance"
    meaning: str
    unit: str
    range: str
    check: Callable[[Any], bool]
    note: str = ""


def _pos(x):
    return np.all(np.asarray(x) > 0)


def _nonneg(x):
    return np.all(np.asarray(x) >= 0)


def _open01(x):
    return 0 < x < 1


def _half_open01(x):
    return 0 <= x < 1


def _closed01(x):
    return 0 <= x <= 1


def _sym_pd(M):
    M = np.asarray(M, float)
    return np.allclose(M, M.T) and np.all(np.linalg.eigvalsh(0.5 * (M + M.T)) > 0)


def _sym_psd(M):
    M = np.asarray(M, float)
    return np.allclose(M, M.T) and np.all(np.linalg.eigvalsh(0.5 * (M + M.T)) >= -1e-12)


V, G = "vehicle", "guidance"
SPECS: tuple[Spec, ...] = (
    Spec("m", V, "mass", "kg", "> 0", _pos),
    Spec("g", V, "gravitational acceleration", "m/s^2", "> 0", _pos),
    Spec("inertia", V, "diagonal of the inertia matrix", "kg m^2", "3 values > 0",
         lambda x: np.shape(x) == (3,) and _pos(x)),
    Spec("arm", V, "arm length l (rotor distance from barycentre)", "m", "> 0", _pos),
    Spec("c_T", V, "propeller drag coefficient", "m", "> 0", _pos),
    Spec("T_min", V, "minimum rotor thrust", "N", "> 0", _pos),
    Spec("T_max", V, "maximum rotor thrust", "N", "> T_min", _pos),
    Spec("phi_max", V, "roll limit", "rad", "(0, pi/2)", lambda x: 0 < x < math.pi / 2),
    Spec("theta_max", V, "pitch limit", "rad", "(0, pi/2)", lambda x: 0 < x < math.pi / 2),
    Spec("radius", V, "radius of the UAV's bounding sphere", "m", "> 0", _pos),
    Spec("mu1", G, "explored-ratio threshold of partitions", "-", "(0, 1)", _open01, "chapter 0.90"),
    Spec("mu2", G, "goal blend (3.1): 1 nearest, 0 largest", "-", "[0, 1]", _closed01, "choice 0.5"),
    Spec("mu3", G, "minimum half-edge of a dividing child", "m", "> voxel / 2", _pos, "chapter 1.00"),
    Spec("mu4", G, "explored voxels for a child to divide", "voxels", "integer >= 1",
         lambda x: float(x) >= 1 and float(x) == int(x), "chapter 16"),
    Spec("mu5", G, "obstacle ratio for a child to divide", "-", "[0, 1)", _half_open01, "chapter 0.28"),
    Spec("mu6", G, "start of the kappa band (3.5)", "m", "> 0", _pos, "tactical 0.8, reckless 0.6"),
    Spec("mu7", G, "end of the kappa band (3.5)", "m", "> mu6", _pos, "tactical 1.6, reckless 1.4"),
    Spec("mu8", G, "minimum of kappa", "-", "[0, 1)", _half_open01, "tactical 0.45, reckless 0.75"),
    Spec("n_az", G, "azimuth pyramid count (mu9 = pi / n_az)", "-", ">= 3, n_az n_el <= 64",
         lambda x: int(x) >= 3, "choice 8"),
    Spec("n_el", G, "elevation pyramid count (mu10 = pi / (2 n_el))", "-", ">= 2, n_az n_el <= 64",
         lambda x: int(x) >= 2, "choice 4"),
    Spec("mu11", G, "parent-ellipsoid shrink", "-", "> 1", lambda x: x > 1, "choice 1.1"),
    Spec("mu12", G, "O_c inflation (3.33)", "-", "> 0", _pos, "choice 0.1"),
    Spec("mu13", G, "waypoint-tracking share (3.40): 1 reckless", "-", "(0, 1]",
         lambda x: 0 < x <= 1, "reckless 1, tactical 0.6 (choice)"),
    Spec("mu14", G, "f_sat scale: pull fades beyond 1/mu14", "1/m", "> 0", _pos, "choice 0.5"),
    Spec("mu15", G, "sheltered distance (3.47a)", "m", "> 0", _pos, "choice 0.8"),
    Spec("mu16", G, "exposed distance (3.47a)", "m", "> mu15", _pos, "choice 1.6"),
    Spec("mu17", G, "terminal acceleration when exposed", "m/s^2", ">= 0, inside the tilt polygon",
         _nonneg, "choice 0.5"),
    Spec("mu18", G, "direction blend of the terminal acceleration (3.47b)", "-", "[0, 1]", _closed01,
         "choice 0.5"),
    Spec("R_r", G, "position weight R~_r (3.38a)", "1/m^2", "symmetric 3x3", lambda x: np.shape(x) == (3, 3)),
    Spec("R_rl", G, "cross weight R~_rl (3.38a)", "-", "3x4", lambda x: np.shape(x) == (3, 4)),
    Spec("R_l", G, "input weight R_l (3.38a)", "s^8/m^2", "symmetric positive definite 4x4",
         lambda x: np.shape(x) == (4, 4) and _sym_pd(x)),
    Spec("q_psi", G, "yaw weight", "1/rad^2", "> 0", _pos, "choice 0.5"),
    Spec("q_r", G, "linear position weight q~_r", "1/m", "3 values", lambda x: np.shape(x) == (3,)),
    Spec("q_l", G, "linear input weight q~_l", "-", "4 values", lambda x: np.shape(x) == (4,)),
    Spec("R_rf", G, "terminal position weight R_rf (3.38b)", "1/m^2", "symmetric PSD 3x3",
         lambda x: np.shape(x) == (3, 3) and _sym_psd(x)),
    Spec("nu_dis", G, "discount factor of later segments", "-", "(0, 1)", _open01, "choice 0.9"),
    Spec("nu_s", G, "path stride (waypoints in the horizon)", "-", "integer >= 1", lambda x: int(x) >= 1),
    Spec("n_t", G, "MPC steps per segment", "-", "integer >= 1", lambda x: int(x) >= 1),
    Spec("dT", G, "MPC sample time", "s", "> 0", _pos, "choice 0.05"),
    Spec("hurwitz_r", G, "gains [A_r0..A_r3] of (3.18)", "-", "Hurwitz polynomial", lambda x: np.shape(x) == (4,),
         "poles at -2 (x4)"),
    Spec("hurwitz_psi", G, "gains [A_psi0, A_psi1] of (3.18)", "-", "Hurwitz polynomial",
         lambda x: np.shape(x) == (2,), "poles at -2 (x2)"),
    Spec("eps", G, "epsilon of (3.12) for vertical segments", "-", "> 0", _pos),
    Spec("psi_max", G, "yaw bound about psi_f (3.34)", "rad", "(0, pi]", lambda x: 0 < x <= math.pi),
    Spec("v_bar", G, "minimum speed in the Bubble Bath radius", "m/s", "> 0", _pos),
    Spec("v_cap", G, "maximum speed in the Bubble Bath radius", "m/s", ">= v_bar", _pos),
    Spec("nominal_speed", G, "nominal speed for timing and offline corridors", "m/s", "> 0", _pos),
    Spec("fov_h", G, "camera horizontal field of view (full)", "rad", "(0, pi)", lambda x: 0 < x < math.pi),
    Spec("fov_v", G, "camera vertical field of view (full)", "rad", "(0, pi)", lambda x: 0 < x < math.pi),
    Spec("cam_range", G, "camera range", "m", "> 0", _pos),
    Spec("sensing_radius", G, "sensing radius (polytope offsets where a pyramid is empty)", "m", "> 0", _pos),
    Spec("voxel", G, "scenario voxel edge", "m", "> 0", _pos),
    Spec("extra_clearance", G, "optional extra planner clearance", "m", ">= 0", _nonneg),
    Spec("safety_radius_factor", G, "all-around H radius in margins", "-", ">= 0", _nonneg),
    Spec("K_H", G, "maximum points kept in H", "-", "integer >= 1", lambda x: int(x) >= 1),
    Spec("connectivity", G, "planner neighbourhood", "-", "6, 18 or 26", lambda x: int(x) in (6, 18, 26)),
    Spec("r_danger", G, "danger cylinder radius (Alg. 3.3)", "m", "> 0", _pos),
    Spec("h_danger", G, "danger cylinder semi-height (Alg. 3.3)", "m", "> 0", _pos),
    Spec("cone_height", G, "blind cone height (Alg. 3.3)", "m", "> 0", _pos, "choice 5.0 = camera range"),
    Spec("M", G, "vertical bias of (3.6)", "-", ">= 1", lambda x: x >= 1),
    Spec("M1", G, "one-sided vertical bias of (3.6)", "-", "> 1", lambda x: x > 1),
    Spec("n_rays", G, "rays cast from C_origins", "-", "integer >= 1", lambda x: int(x) >= 1),
    Spec("terminal_penalty", G, "exact L1 penalty of the soft terminal conditions", "-", "> 0", _pos),
    Spec("terminal_tol", G, "slack above which the terminal is reported softened", "-", "> 0", _pos),
    Spec("elastic_penalty", G, "elastic-slack penalty", "-", "> 0", _pos),
    Spec("infeas_tol", G, "elastic slack above which the QP is primal infeasible", "-", "> 0", _pos),
    Spec("tilt_sides", G, "sides of the inner tilt polygon", "-", "integer >= 3", lambda x: int(x) >= 3),
    Spec("thrust_reserve", G, "thrust reserve Delta for the moments", "N", ">= 0", _nonneg),
    Spec("clip_floor", G, "floor of each normalized g_barrier factor", "-", "(0, 1)", _open01),
    Spec("n_infeas", G, "consecutive infeasible MPC steps that end a rollout", "-", "integer >= 1",
         lambda x: int(x) >= 1),
    Spec("eps_att", G, "attitude margin to pi/2 that ends a rollout", "rad", "(0, pi/2)",
         lambda x: 0 < x < math.pi / 2),
)
SPEC_BY_NAME = {s.name: s for s in SPECS}


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _hurwitz(coeffs_low_to_high):
    # x^(n) = sum_k a_k x^(k)  ->  s^n - a_{n-1} s^{n-1} - ... - a_0
    poly = np.concatenate([[1.0], -np.asarray(coeffs_low_to_high, float)[::-1]])
    return np.all(np.real(np.roots(poly)) < 0)


def validate(p: Params) -> Params:
    """Check every concrete parameter against :data:`SPECS` and the cross conditions.

    Raises:
        ParameterError: naming the first offending parameter and its allowed range.
    Traced values (inside jit/vmap) are skipped: validate at the API boundary.
    """
    if not isinstance(p, Params):
        raise ParameterError(f"expected jaxguide.Params, got {type(p).__name__}")
    for s in SPECS:
        obj = p.vehicle if s.group == V else p.guidance
        x = getattr(obj, s.name)
        if not _is_concrete(x):
            continue
        xa = np.asarray(x)
        if xa.dtype.kind in "fc" and not np.all(np.isfinite(xa)):
            raise ParameterError(f"parameter {s.name} ({s.meaning}) is not finite: {x!r}")
        try:
            ok = bool(s.check(x.item() if xa.ndim == 0 and hasattr(x, "item") else x))
        except Exception:  # noqa: BLE001 - a check that cannot run means a malformed value
            ok = False
        if not ok:
            raise ParameterError(f"parameter {s.name} ({s.meaning}) = {x!r} is outside its range {s.range} [{s.unit}]")
    v, g = p.vehicle, p.guidance
    conc = all(_is_concrete(x) for x in jax.tree_util.tree_leaves(p))
    if not conc:
        return p
    if g.n_az * g.n_el > 64:
        raise ParameterError(f"n_az * n_el = {g.n_az * g.n_el} exceeds 64 planes (range: n_az n_el <= 64)")
    if not float(v.T_max) > float(v.T_min):
        raise ParameterError(f"parameter T_max = {v.T_max} must exceed T_min = {v.T_min}")
    if 4 * float(v.T_max) <= float(v.m * v.g) or 4 * float(v.T_min) >= float(v.m * v.g):
        raise ParameterError("hover thrust m g must lie in (4 T_min, 4 T_max)")
    if not float(g.mu7) > float(g.mu6):
        raise ParameterError(f"parameter mu7 = {g.mu7} must exceed mu6 = {g.mu6} (range 0 < mu6 < mu7)")
    if not float(g.mu16) > float(g.mu15):
        raise ParameterError(f"parameter mu16 = {g.mu16} must exceed mu15 = {g.mu15} (range 0 < mu15 < mu16)")
    if not float(g.mu3) > 0.5 * float(g.voxel):
        raise ParameterError(f"parameter mu3 = {g.mu3} must exceed voxel / 2 = {0.5 * float(g.voxel)} m")
    if not float(g.v_cap) >= float(g.v_bar):
        raise ParameterError(f"parameter v_cap = {g.v_cap} must be >= v_bar = {g.v_bar}")
    if not _hurwitz(g.hurwitz_r):
        raise ParameterError(f"parameter hurwitz_r = {g.hurwitz_r} is not Hurwitz (range: all roots Re < 0)")
    if not _hurwitz(g.hurwitz_psi):
        raise ParameterError(f"parameter hurwitz_psi = {g.hurwitz_psi} is not Hurwitz (range: all roots Re < 0)")
    # erratum 15: R_l > 0 and the Schur complement R~_r - R~_rl R_l^-1 R~_rl^T > 0 (factor 2 if strict)
    R_r, R_rl, R_l = (np.asarray(a, float) for a in (g.R_r, g.R_rl, g.R_l))
    k = 2.0 if g.erratum15_strict else 1.0
    schur = R_r - k * R_rl @ np.linalg.solve(R_l, R_rl.T)
    if not _sym_pd(schur) or not _sym_pd(R_r):
        raise ParameterError(
            "weights R_r, R_rl, R_l violate erratum 15: need R_l > 0 and R_r - R_rl R_l^-1 R_rl^T > 0"
        )
    # mu17 inside the tilt polygon and thrust bounds for every direction
    dirs = _sphere_dirs(2000)
    if np.any(in_tilt_polygon_margin(p, float(g.mu17) * dirs) < 0):
        raise ParameterError(
            f"parameter mu17 = {g.mu17} m/s^2 leaves the tilt polygon / thrust bounds in some direction "
            f"(range: 0 <= mu17 <= {max_mu17(p):.3f} for these vehicle limits)"
        )
    return p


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


# ----------------------------------------------------------------------------------------------
# presets

TACTICAL = Params(Vehicle(), Guidance(mu6=0.8, mu7=1.6, mu8=0.45, mu13=0.6))
RECKLESS = Params(Vehicle(), Guidance(mu6=0.6, mu7=1.4, mu8=0.75, mu13=1.0))
PRESETS = {"tactical": TACTICAL, "reckless": RECKLESS}


def preset(name: str) -> Params:
    """The named preset ("tactical" or "reckless")."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ParameterError(f"unknown preset {name!r}; allowed: {sorted(PRESETS)}") from None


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
