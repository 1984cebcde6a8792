"""Quadrotor parameters, as data with units (Flightmare's agile-flight quadrotor)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaprt.contract import GRAVITY_M_S2


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical and low-level control parameters of the simulated quadrotor.

    Rotor layout (body FRD, X configuration), index: position, spin:
      0 front-right (+x, +y) CCW, 1 rear-left (-x, -y) CCW,
      2 front-left (+x, -y) CW,   3 rear-right (-x, +y) CW
    (PX4's quad-X numbering). A CCW-spinning rotor (seen from above) produces a
    reaction torque that yaws the body clockwise seen from above, i.e. +yaw in FRD.
    """

    mass_kg: float = 0.752  # kg
    inertia_kg_m2: tuple[float, float, float] = (0.0025, 0.0021, 0.0043)  # diag Jxx, Jyy, Jzz, kg m^2
    arm_x_m: float = 0.075  # |x| of each rotor, m
    arm_y_m: float = 0.10  # |y| of each rotor, m
    motor_tau_s: float = 0.033  # first-order motor time constant, s
    max_twr: float = 4.6  # all four motors at max thrust / weight
    min_motor_thrust_n: float = 0.0  # N per motor
    torque_coeff_m: float = 0.016  # rotor drag torque / thrust, m
    rate_gain_per_s: tuple[float, float, float] = (20.0, 20.0, 40.0)  # P gains on p, q, r, 1/s
    drag_coeff_n_s_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # linear body drag, N s/m
    physics_dt_s: float = 0.005  # RK4 step, s (4 substeps per 20 ms control period)

    @property
    def weight_n(self) -> float:
        return self.mass_kg * GRAVITY_M_S2

    @property
    def max_motor_thrust_n(self) -> float:
        return self.max_twr * self.weight_n / 4.0

    @property
    def hover_thrust(self) -> float:
        """Normalised (0..1) thrust that holds hover: PX4's MPC_THR_HOVER."""
        return 1.0 / self.max_twr

    @property
    def inertia(self) -> np.ndarray:
        return np.diag(self.inertia_kg_m2)

    @property
    def rotor_positions_m(self) -> np.ndarray:
        ax, ay = self.arm_x_m, self.arm_y_m
        return np.array([[ax, ay, 0.0], [-ax, -ay, 0.0], [ax, -ay, 0.0], [-ax, ay, 0.0]])

    @property
    def rotor_spin(self) -> np.ndarray:
        """+1 for CCW (seen from above), -1 for CW."""
        return np.array([1.0, 1.0, -1.0, -1.0])

    @property
    def allocation(self) -> np.ndarray:
        """Matrix B (4x4): [T, tau_x, tau_y, tau_z] = B @ f, motor thrusts f in N.

        Thrust acts along body -z; tau = r x F with F = (0, 0, -f):
        tau_x = -y f, tau_y = x f; yaw torque = spin * torque_coeff * f.
        """
        r = self.rotor_positions_m
        return np.vstack([np.ones(4), -r[:, 1], r[:, 0], self.rotor_spin * self.torque_coeff_m])

    @property
    def allocation_inv(self) -> np.ndarray:
        return np.linalg.inv(self.allocation)


DEFAULT_PARAMS = QuadrotorParams()
