"""The forward models stepped with their inputs held: the forward FMUs, the open-loop replay
of an inverse run and the forward PID simulation (:mod:`invdyn.forward_pid`) all step a
:class:`ForwardStepper`, on the model's compiled forward step (:mod:`invdyn.forward_kernel`).

:class:`ForwardStepper` holds what every power train shares (the state vector, the driveline
state, the gear, the input checks); a model's stepper says how a gear change acts on its state
and what its outputs are: :class:`SPForwardStepper` here, ``FPForwardStepper`` in
:mod:`invdyn.fp_forward`.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np

from . import sp
from .cycles import Cycle
from .driver import smoothed_grade
from .forward_kernel import MAX_SUBSTEP, DrivelineStepper
from .modeldef import ModelDefinition


def check_inputs(A_eff, brake_force, gear, P: sp.SPParams, road_grade=0.0):
    """Raise ValueError for inputs outside their physical range."""
    if not (np.isfinite(road_grade) and abs(road_grade) <= sp.MAX_ROAD_GRADE):
        raise ValueError(f"road_grade = {road_grade} rad outside [-{sp.MAX_ROAD_GRADE}, {sp.MAX_ROAD_GRADE}] rad "
                         f"(a 30 % grade; the angle in radians, not per cent)")
    if not (np.isfinite(A_eff) and 0.0 <= A_eff <= 1.5 * P.throttle_area_max):
        raise ValueError(f"A_eff = {A_eff} m2 outside [0, {1.5 * P.throttle_area_max:g}] m2")
    if not (np.isfinite(brake_force) and brake_force >= 0.0):
        raise ValueError(f"brake_force = {brake_force} N must be finite and >= 0")
    if not (0 <= int(gear) <= P.n_gears) or int(gear) != gear:
        raise ValueError(f"gear = {gear} must be an integer in 0..{P.n_gears}")


class ForwardStepper(ABC):
    """A power train's forward model advanced step by step (the forward FMU's slave, the replay,
    the forward PID loop).

    ``x``: the model's states (in the order of its compiled module's ``STATES``), then fuel mass
    [kg] and distance [m]; ``driveline``: the driveline state (:attr:`ModelDefinition.driveline`);
    ``gear``: the engaged gear (0 = neutral); ``inputs``: (A_eff [m2], brake_force [N], gear,
    road_grade [rad]) of the last step. Subclasses set :attr:`model` and :attr:`params_type` and
    give :meth:`reset`, :meth:`outputs` and, where a gear change acts on the state, :meth:`engage`.
    """

    model: ClassVar[ModelDefinition]
    params_type: ClassVar[type]

    def __init__(self, params=None, max_substep: float = MAX_SUBSTEP):
        self.P = params or self.params_type()
        self.kernel = DrivelineStepper(self.model, self.P, max_substep)
        self.reset()

    @abstractmethod
    def reset(self, v0: float = 0.0, p0: float | None = None):
        """At rest (or rolling at v0 [m/s]) in neutral, the engine idling; p_i = p0 [Pa] or idle."""

    @abstractmethod
    def outputs(self) -> dict:
        """The outputs after the last step, by name (the forward FMU's outputs)."""

    def engage(self, gear: int) -> None:
        """Engage ``gear`` (0 = neutral) at the start of a step."""
        self.gear = gear

    def input_vector(self, A_eff: float, brake_force: float, gear: int, road_grade: float) -> np.ndarray:
        """The inputs in the order of the compiled step (the model's ``INPUTS``)."""
        values = {"A_eff": A_eff, "brake_force": brake_force, "drive_ratio": float(sp.total_ratio(gear, self.P)),
                  "road_grade": road_grade}
        return np.array([values[name] for name in self.kernel.inputs], dtype=float)

    def step(self, t: float, h: float, A_eff: float, brake_force: float, gear: int, road_grade: float = 0.0):
        """Advance from t to t + h [s] with the inputs held (``road_grade`` [rad], positive uphill);
        a gear change applies at t."""
        check_inputs(A_eff, brake_force, gear, self.P, road_grade)
        if not (np.isfinite(h) and h >= 0.0):
            raise ValueError(f"step size h = {h} s must be finite and >= 0")
        gear = int(gear)
        self.engage(gear)
        self.inputs = (float(A_eff), float(brake_force), gear, float(road_grade))
        if h > 0.0:
            end, _, t_switch = self.kernel.advance(self.x, self.driveline, self.input_vector(*self.inputs), h)
            self._switched(t, end, t_switch)
        self.t = t + h

    def step_driven(self, t: float, h: float, road_grade: float, cycle_time: np.ndarray, cycle_speed: np.ndarray,
                    driver: np.ndarray, control: np.ndarray) -> int:
        """Advance from t to t + h [s] in the engaged gear with the throttle and brake set by the
        PID driver (:meth:`invdyn.forward_kernel.DrivelineStepper.advance_driven`). Returns the
        RK4 sub-steps taken."""
        u = self.input_vector(0.0, 0.0, self.gear, road_grade)
        end, _, substeps, t_switch = self.kernel.advance_driven(self.x, self.driveline, u, t, h, cycle_time,
                                                                cycle_speed, driver, control)
        self._switched(t, end, t_switch)
        self.t = t + h
        return substeps

    def _switched(self, t: float, end: str, t_switch: float | None) -> None:
        """Note the driveline state at the end of a step from t (its last switch at t + t_switch)."""
        self.driveline = end


class SPForwardStepper(ForwardStepper):
    """The forward SP model. State: speed v [m/s], manifold pressure p_i [Pa], fuel mass [kg],
    distance [m]. Starts at rest with the engine idling in neutral."""

    model, params_type = sp.MODEL, sp.SPParams

    def reset(self, v0: float = 0.0, p0: float | None = None):
        self.t = 0.0
        self.x = np.array([v0, sp.idle_state(self.P)[1] if p0 is None else p0, 0.0, 0.0])
        self.driveline, self.gear = "engaged", 0
        self.inputs = (sp.idle_state(self.P)[2], 0.0, 0, 0.0)

    def outputs(self) -> dict:
        P = self.P
        v, p, fuel, dist = self.x
        A_eff, brake_force, gear, grade = self.inputs
        omega = float(sp.engine_speed(v, gear, P)[0])
        accel = float(sp.acceleration(v, p, gear, brake_force, P, grade))
        wheel = float(sp.wheel_force(v, accel, grade, P)) + (brake_force if v > 0.0 or accel != 0.0 else 0.0) if gear > 0 else 0.0
        return {"v": float(v), "omega_e": omega, "p_i": float(p), "fuel_rate": float(sp.fuel_rate(omega, p, P)),
                "fuel_mass": float(fuel), "distance": float(dist), "F_wheel": float(wheel)}


def road_grade_steps(cycle: Cycle, t: np.ndarray, a: float) -> np.ndarray:
    """The cycle's road grade [rad] smoothed with half-width ``a`` [s] (as the inverse smooths it)
    and averaged over each step of the grid ``t``: what a forward run holds over each step.
    Zeros on level road."""
    grade = smoothed_grade(cycle, a)
    return np.zeros(len(t)) if grade is None else grade.step_means(t)
