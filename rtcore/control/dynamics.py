"""The robot model the controller believes in (the nominal M and n of Eqs. 5, 12-14).

rtcore does not import the plant; the wiring (the CLI) hands it any object with
this float API, normally ``rtcore.sim_plant.model.PumaArm`` built from the nominal YAML.
"""

from __future__ import annotations

from typing import Protocol


class DynamicsModel(Protocol):
    constants: tuple[float, ...]
    """The 15 constants of Eq. 1's closed form (``rtcore.sim_plant.model.ArmConstants``'
    order): what the compiled controller evaluates M and n from."""

    def mass_matrix_f(self, q2: float, q3: float) -> tuple[float, float, float]:
        """(M11, M12, M22) of the symmetric 2x2 mass matrix."""

    def bias_torque_f(self, q2: float, q3: float, qd2: float, qd3: float,
                      vs2: float | None = None, vs3: float | None = None) -> tuple[float, float]:
        """n(q, q'): Coriolis, centripetal, friction and gravity torques, N*m; the Coulomb
        term takes its sign from (vs2, vs3) when given, else from q'."""

    def dynamics_f(self, q2: float, q3: float, qd2: float, qd3: float,
                   vs2: float, vs3: float) -> tuple[float, float, float, float, float]:
        """(M11, M12, M22, n2, n3) in one evaluation, Coulomb sign from (vs2, vs3)."""
