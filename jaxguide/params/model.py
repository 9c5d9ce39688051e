"""The parameter pytrees (vehicle, guidance), their derived quantities and the presets; see :mod:`jaxguide.params`."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

import jax
import numpy as np

from jaxguide.pyramids import alpha_max


class ParameterError(ValueError):
    """A parameter is outside its documented type or range (the message names it and the range).

    Attributes:
        name: the parameter (None when the error concerns no single one).
        value: the offending value.
        where: the entry point that checked it.
    """

    def __init__(self, message: str, *, name: str | None = None, value: Any = None, where: str | None = None):
        super().__init__(message)
        self.name, self.value, self.where = name, value, where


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
    cam_n_h: int = _static(24)  # rays across fov_h per frame (sims/camera.py)
    cam_n_v: int = _static(18)  # rays across fov_v per frame
    cam_rate: Any = 4.0  # camera frames per second (Hz)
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

    def to_json(self, indent: int | None = 1) -> str:
        """Every field (static ones too) as JSON with a schema version; see :mod:`jaxguide.params.io`."""
        from jaxguide.params import io

        return io.to_json(self, indent)

    @staticmethod
    def from_json(text: str, base: Params | None = None, validate: bool = True) -> Params:
        """Parameters from :meth:`to_json` text, validated; missing fields from ``base`` (:mod:`jaxguide.params.io`)."""
        from jaxguide.params import io

        return io.from_json(text, base, validate)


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


