"""JSBSim wrapper: loads the bundled ECoPS airframe and exposes its state in SI units.

The rest of the simulator never touches JSBSim property names; it sees `FdmState` (metres,
m/s, radians, compass headings) and sets normalised controls. JSBSim runs at a fixed rate
(`FDM_RATE_HZ`); callers advance it by whole steps.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import jsbsim

# JSBSim prints a banner on stdout unless this is set before the first FGFDMExec.
jsbsim.FGJSBBase().debug_lvl = 0  # type: ignore[no-untyped-call]

FT = 0.3048
FDM_RATE_HZ = 120
# Throttle slew limit (full range in 2 s): spinning the propeller up faster rolls the
# airframe hard by reaction torque, and a step from rest gives NaNs.
THROTTLE_SLEW_PER_S = 0.5
AIRCRAFT = "ecops_uav"
DATA_ROOT = Path(__file__).resolve().parent


@dataclass(frozen=True)
class FdmState:
    t_s: float
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    alt_agl_m: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float  # compass heading of the nose, [0, 2 pi)
    p_rad_s: float
    q_rad_s: float
    r_rad_s: float
    vn_mps: float
    ve_mps: float
    vd_mps: float
    airspeed_mps: float
    beta_rad: float
    throttle: float
    shaft_power_w: float
    on_ground: bool

    @property
    def groundspeed_mps(self) -> float:
        return math.hypot(self.vn_mps, self.ve_mps)

    @property
    def course_rad(self) -> float:
        return math.atan2(self.ve_mps, self.vn_mps) % (2 * math.pi)


class Fdm:
    """One JSBSim aircraft. Not thread-safe; one per process is the intended use."""

    def __init__(self, terrain_alt_m: float = 0.0) -> None:
        self._fdm = jsbsim.FGFDMExec(os.fspath(DATA_ROOT), None)
        self._fdm.set_debug_level(0)
        self._fdm.set_aircraft_path("aircraft")
        self._fdm.set_engine_path("engine")
        self._fdm.set_systems_path("systems")
        if not self._fdm.load_model(AIRCRAFT):
            raise RuntimeError(f"JSBSim could not load {AIRCRAFT} from {DATA_ROOT}")
        self._fdm.set_dt(1.0 / FDM_RATE_HZ)
        self.terrain_alt_m = terrain_alt_m
        self._throttle = 0.0
        self._throttle_target = 0.0

    def init(
        self,
        lat_deg: float,
        lon_deg: float,
        alt_msl_m: float,
        heading_deg: float,
        airspeed_mps: float,
        on_ground: bool = False,
        wind_ne_mps: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """Place the aircraft; `wind_ne_mps` is the steady wind (where the air moves to)."""
        f = self._fdm
        # In the air the initial-condition wind makes `vt-fps` an airspeed (on the ground the
        # aircraft starts at rest); the atmosphere's wind keeps blowing afterwards.
        ic_wind = (0.0, 0.0) if on_ground else wind_ne_mps
        f["ic/vw-north-fps"] = ic_wind[0] / FT
        f["ic/vw-east-fps"] = ic_wind[1] / FT
        f["ic/terrain-elevation-ft"] = self.terrain_alt_m / FT
        f["ic/lat-geod-deg"] = lat_deg
        f["ic/long-gc-deg"] = lon_deg
        f["ic/psi-true-deg"] = heading_deg
        if on_ground:
            f["ic/h-agl-ft"] = 0.21 / FT
            f["ic/vt-fps"] = 0.0
            f["ic/alpha-deg"] = 0.0
        else:
            f["ic/h-sl-ft"] = alt_msl_m / FT
            f["ic/vt-fps"] = airspeed_mps / FT
            f["ic/alpha-deg"] = 3.0
        if not f.run_ic():
            raise RuntimeError("JSBSim rejected the initial conditions")
        f["atmosphere/wind-north-fps"] = wind_ne_mps[0] / FT
        f["atmosphere/wind-east-fps"] = wind_ne_mps[1] / FT
        f["propulsion/set-running"] = -1
        self._throttle = 0.0

    def set_controls(self, aileron: float, elevator: float, rudder: float, throttle: float) -> None:
        """Normalised commands in [-1, 1] (throttle [0, 1]); see the airframe's sign conventions.

        Throttle is slew-limited: a step from a stopped propeller makes JSBSim's propeller
        model produce NaNs (SPEC 4), and a real ESC ramps too.
        """
        f = self._fdm
        f["fcs/aileron-cmd-norm"] = aileron
        f["fcs/elevator-cmd-norm"] = elevator
        f["fcs/rudder-cmd-norm"] = rudder
        self._throttle_target = min(1.0, max(0.0, throttle))

    def run(self, steps: int) -> None:
        f = self._fdm
        max_step = THROTTLE_SLEW_PER_S / FDM_RATE_HZ
        target = self._throttle_target
        for _ in range(steps):
            delta = max(-max_step, min(max_step, target - self._throttle))
            self._throttle += delta
            f["fcs/throttle-cmd-norm[0]"] = self._throttle
            f.run()

    def state(self) -> FdmState:
        f = self._fdm
        alt_msl = f["position/h-sl-ft"] * FT
        return FdmState(
            t_s=f["simulation/sim-time-sec"],
            lat_deg=f["position/lat-geod-deg"],
            lon_deg=f["position/long-gc-deg"],
            alt_msl_m=alt_msl,
            alt_agl_m=alt_msl - self.terrain_alt_m,
            roll_rad=f["attitude/phi-rad"],
            pitch_rad=f["attitude/theta-rad"],
            yaw_rad=f["attitude/psi-rad"] % (2 * math.pi),
            p_rad_s=f["velocities/p-rad_sec"],
            q_rad_s=f["velocities/q-rad_sec"],
            r_rad_s=f["velocities/r-rad_sec"],
            vn_mps=f["velocities/v-north-fps"] * FT,
            ve_mps=f["velocities/v-east-fps"] * FT,
            vd_mps=f["velocities/v-down-fps"] * FT,
            airspeed_mps=f["velocities/vt-fps"] * FT,
            beta_rad=f["aero/beta-rad"],
            throttle=self._throttle,
            shaft_power_w=max(0.0, f["propulsion/engine[0]/power-hp"] * 745.7),
            on_ground=bool(f["gear/wow"]) or alt_msl - self.terrain_alt_m < 0.25,
        )

    def set_brakes(self, on: bool) -> None:
        value = 1.0 if on else 0.0
        self._fdm["fcs/left-brake-cmd-norm"] = value
        self._fdm["fcs/right-brake-cmd-norm"] = value

    def steer(self, value: float) -> None:
        self._fdm["fcs/steer-cmd-norm"] = value
