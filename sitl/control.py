"""Fixed-wing control laws: attitude loops, L1 lateral guidance and a TECS speed/height loop.

Pure functions and small stateful controllers over floats; no JSBSim, no I/O. Local positions
are (north_m, east_m) like `ecops.geo`; headings are compass radians; a positive lateral
acceleration turns right.

References (equations, not code): Park, Deyst & How, "A New Nonlinear Guidance Logic for
Trajectory Tracking" (AIAA GNC 2004) for L1; Lambregts, "Vertical flight path and speed control
autopilot design using total energy principles" (AIAA 1983) for TECS; the loiter capture rule
follows the L1 paper's circle-following extension.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

G = 9.80665


def clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class Gains:
    roll_kp: float = 1.6
    roll_kd: float = 0.18
    roll_ki: float = 0.3
    pitch_kp: float = 2.2
    pitch_kd: float = 0.35
    pitch_ki: float = 0.8
    yaw_beta_k: float = 2.0
    l1_period_s: float = 15.0
    l1_damping: float = 0.75
    max_bank_rad: float = math.radians(32.0)  # demand limit; overshoot stays under 35
    max_pitch_rad: float = math.radians(20.0)
    min_pitch_rad: float = math.radians(-15.0)
    max_climb_mps: float = 3.0
    max_sink_mps: float = 3.0
    height_tau_s: float = 4.0
    speed_tau_s: float = 3.0
    thr_trim: float = 0.28
    thr_per_ste_rate: float = 1.0 / 55.0  # throttle per (m^2/s^3): ~full power / mass
    thr_ki: float = 0.015
    thr_kp: float = 0.6
    pitch_trim_rad: float = math.radians(2.0)
    seb_kp: float = 0.8
    seb_ki: float = 0.08


@dataclass(frozen=True)
class SurfaceCommands:
    aileron: float
    elevator: float
    rudder: float
    throttle: float


class AttitudeController:
    """Roll/pitch tracking with rate damping, turn-compensated pitch and a sideslip damper."""

    def __init__(self, gains: Gains) -> None:
        self.g = gains
        self._roll_i = 0.0
        self._pitch_i = 0.0

    def reset(self) -> None:
        self._roll_i = 0.0
        self._pitch_i = 0.0

    def update(
        self,
        roll_dem: float,
        pitch_dem: float,
        roll: float,
        pitch: float,
        p: float,
        q: float,
        r: float,
        beta: float,
        airspeed: float,
        dt: float,
    ) -> tuple[float, float, float]:
        g = self.g
        # Control power scales with dynamic pressure: normalise gains to cruise (18 m/s).
        scale = clamp((18.0 / max(airspeed, 8.0)) ** 2, 0.5, 3.0)
        e_roll = roll_dem - roll
        self._roll_i = clamp(self._roll_i + e_roll * dt * g.roll_ki, -0.2, 0.2)
        aileron = scale * (g.roll_kp * e_roll - g.roll_kd * p + self._roll_i)
        # In a banked turn the nose must pitch up at q = g tan(phi) sin(phi) / V.
        cos_roll = max(math.cos(roll), 0.3)
        q_turn = G * math.tan(clamp(roll, -1.2, 1.2)) * math.sin(roll) / max(airspeed, 8.0)
        e_pitch = pitch_dem - pitch
        self._pitch_i = clamp(self._pitch_i + e_pitch * dt * g.pitch_ki, -0.4, 0.4)
        pitch_cmd = g.pitch_kp * e_pitch - g.pitch_kd * (q - q_turn) + self._pitch_i
        pitch_cmd += 0.15 * (1.0 / cos_roll - 1.0)
        elevator = -scale * pitch_cmd  # elevator > 0 is nose down
        rudder = scale * g.yaw_beta_k * beta
        return clamp(aileron, -1, 1), clamp(elevator, -1, 1), clamp(rudder, -1, 1)


def l1_distance(gains: Gains, groundspeed: float) -> float:
    return max(gains.l1_damping * gains.l1_period_s * max(groundspeed, 5.0) / math.pi, 20.0)


def l1_track(
    gains: Gains,
    pos: tuple[float, float],
    vel: tuple[float, float],
    a: tuple[float, float],
    b: tuple[float, float],
) -> tuple[float, float]:
    """Lateral acceleration (m/s^2, + right) to capture and follow the line a->b.

    Returns (lat_acc, crosstrack_m); crosstrack > 0 means right of the line.
    """
    vn, ve = vel
    gs = max(math.hypot(vn, ve), 1.0)
    l1 = l1_distance(gains, gs)
    k = 4.0 * gains.l1_damping**2
    abn, abe = b[0] - a[0], b[1] - a[1]
    ab_len = math.hypot(abn, abe)
    if ab_len < 1.0:
        return l1_point(gains, pos, vel, b), 0.0
    un, ue = abn / ab_len, abe / ab_len
    pan, pae = pos[0] - a[0], pos[1] - a[1]
    along = pan * un + pae * ue
    xtrack = pan * (-ue) + pae * un  # +: right of track (east of a northbound line)
    dist_a = math.hypot(pan, pae)
    if dist_a > l1 and along / max(dist_a, 1e-6) < -0.7071:
        # Well behind the start of the leg: go to the start point first.
        return l1_point(gains, pos, vel, a), xtrack
    # Velocity components along and across the track.
    v_along = vn * un + ve * ue
    v_cross = vn * (-ue) + ve * un
    nu2 = math.atan2(-v_cross, v_along)  # heading error that closes towards the track
    sin_nu1 = clamp(-xtrack / l1, -0.7071, 0.7071)
    nu = clamp(math.asin(sin_nu1) + nu2, -math.pi / 2, math.pi / 2)
    # A positive nu means the L1 point is to the right of the velocity vector.
    lat_acc = k * gs * gs / l1 * math.sin(nu)
    return lat_acc, xtrack


def l1_point(
    gains: Gains, pos: tuple[float, float], vel: tuple[float, float], p: tuple[float, float]
) -> float:
    """Lateral acceleration to fly straight at a point."""
    vn, ve = vel
    gs = max(math.hypot(vn, ve), 1.0)
    l1 = l1_distance(gains, gs)
    k = 4.0 * gains.l1_damping**2
    bearing = math.atan2(p[1] - pos[1], p[0] - pos[0])
    course = math.atan2(ve, vn)
    nu = clamp(wrap_pi(bearing - course), -math.pi / 2, math.pi / 2)
    return k * gs * gs / l1 * math.sin(nu)


def l1_loiter(
    gains: Gains,
    pos: tuple[float, float],
    vel: tuple[float, float],
    centre: tuple[float, float],
    radius_m: float,
    direction: int,
) -> tuple[float, float]:
    """Lateral acceleration to capture and hold a circle; direction +1 clockwise, -1 anti.

    Returns (lat_acc, radial_error_m).
    """
    vn, ve = vel
    omega = 2.0 * math.pi / gains.l1_period_s
    kx = omega * omega
    kv = 2.0 * gains.l1_damping * omega
    rn, re = pos[0] - centre[0], pos[1] - centre[1]
    dist = math.hypot(rn, re)
    if dist < 0.1:
        rn, re, dist = 0.1, 0.0, 0.1
    urn, ure = rn / dist, re / dist
    err = dist - radius_m
    v_radial = vn * urn + ve * ure
    v_tan = (vn * (-ure) + ve * urn) * direction  # > 0 when circling the right way
    # Circle-following demand: centripetal term + PD on the radial error (towards centre).
    centripetal = max(v_tan, 0.0) ** 2 / max(radius_m, 0.5 * dist, 1.0)
    acc_circ = direction * (centripetal + kx * err + kv * v_radial)
    if dist <= radius_m:
        return acc_circ, err
    # Outside: pursue the tangent point on the correct side; hand over to the circle law as
    # soon as it asks for less turn (this makes the join smooth, no jump to V^2/R).
    alpha = math.asin(clamp(radius_m / dist, -1.0, 1.0))
    bearing = math.atan2(-re, -rn) - direction * alpha
    aim = (pos[0] + 1000.0 * math.cos(bearing), pos[1] + 1000.0 * math.sin(bearing))
    acc_cap = l1_point(gains, pos, vel, aim)
    acc = min(acc_cap, acc_circ) if direction > 0 else max(acc_cap, acc_circ)
    return acc, err


def bank_for(lat_acc: float, gains: Gains) -> float:
    return clamp(math.atan2(lat_acc, G), -gains.max_bank_rad, gains.max_bank_rad)


class Tecs:
    """Total-energy speed/height control: throttle trims total energy, pitch its balance."""

    def __init__(self, gains: Gains) -> None:
        self.g = gains
        self._thr_i = 0.0
        self._pitch_i = 0.0
        self._h_dem: float | None = None
        self._v_prev: float | None = None
        self._vdot = 0.0

    def reset(self) -> None:
        self._thr_i = 0.0
        self._pitch_i = 0.0
        self._h_dem = None
        self._v_prev = None

    def update(
        self,
        h_target: float,
        v_target: float,
        h: float,
        hdot: float,
        v: float,
        dt: float,
        climb_only: bool = False,
    ) -> tuple[float, float]:
        """Return (pitch_dem_rad, throttle)."""
        g = self.g
        if self._v_prev is None:
            self._v_prev = v
        self._vdot += (((v - self._v_prev) / dt) - self._vdot) * min(1.0, dt / 0.3)
        self._v_prev = v
        if self._h_dem is None:
            self._h_dem = h
        # Rate-limited height demand so the aircraft climbs/sinks at bounded rates.
        hdot_dem = clamp(
            (h_target - self._h_dem) / g.height_tau_s, -g.max_sink_mps, g.max_climb_mps
        )
        self._h_dem += hdot_dem * dt
        h_err = self._h_dem - h
        hdot_dem_fb = clamp(hdot_dem + h_err / g.height_tau_s, -g.max_sink_mps, g.max_climb_mps)
        v_err = v_target - v
        vdot_dem = clamp(v_err / g.speed_tau_s, -1.0, 1.0)

        ste_rate_dem = G * hdot_dem_fb + v * vdot_dem
        ste_rate = G * hdot + v * self._vdot
        ste_err = G * h_err + v * v_err
        self._thr_i = clamp(self._thr_i + g.thr_ki * ste_err * dt / max(v, 8.0), -0.3, 0.5)
        throttle = (
            g.thr_trim
            + g.thr_per_ste_rate * (ste_rate_dem + g.thr_kp * (ste_rate_dem - ste_rate))
            + self._thr_i
        )
        if climb_only:
            throttle = 1.0
        throttle = clamp(throttle, 0.0, 1.0)

        # Energy balance: potential minus kinetic; pitch trades one for the other.
        seb_rate_dem = G * hdot_dem_fb - v * vdot_dem
        seb_rate = G * hdot - v * self._vdot
        seb_err = G * h_err - v * v_err
        self._pitch_i = clamp(
            self._pitch_i + g.seb_ki * seb_err * dt / (G * max(v, 8.0)), -0.25, 0.25
        )
        pitch = (
            g.pitch_trim_rad
            + (seb_rate_dem + g.seb_kp * (seb_rate_dem - seb_rate)) / (G * max(v, 8.0))
            + self._pitch_i
        )
        return clamp(pitch, g.min_pitch_rad, g.max_pitch_rad), throttle
