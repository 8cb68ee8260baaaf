"""In-process simulation backend: the plant without a bus (the fast path for batch runs).

Same sampling semantics as the CAN drives: the read at cycle k returns the encoders
sampled after the physics ran one period under the torque written at cycle k-1
(zero-order hold), as a drive samples on SYNC.

Under a wall clock (``clock`` given) the physics runs as many periods as there are
releases since the last read, and the drives sample at the release (the clock's
``release_ns``), as drives sample on a SYNC that the bus master's timer sends on time
whatever the controller's wake-up latency. A missed deadline's skipped periods are time
the arm moved on under the last torque, as a real arm does, not a pause of the world; a
late wake-up alone moves nothing, and the sample's stamp is always its release. The sample
says how many periods it spans (``Measurement.sample_periods``).

The physics of a period runs in ``between_cycles``, which the executive calls in the
slack after each cycle: the arm moves under the torque just written and the drives
sample the encoders at the period's end, as the hardware does while the controller
sleeps. The controller's cycle is then charged what it would cost against real drives
(a read of the sampled values), not the simulator's integration. A read finds that
sample (a period the executive did not give the slack to is integrated there, as are the
extra periods of a missed deadline, and the sample is taken again, the noise generator set
back to where it was before the discarded one); the order of steps, samples and noise
draws, and so every result, is the same as integrating in the read. One outcome differs: a
plant that diverges now raises in ``between_cycles``, so the run stops after the cycle
before (TASK_ERROR "after cycle k: between_cycles raised ..."), not in cycle k's read.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rtcore.drivers.base import Command, JointIO, Measurement

from rtcore.records import DRIVE_DISABLED, DRIVE_ENABLED

if TYPE_CHECKING:    # the backend drives the simulated plant; the plant knows no backend
    from rtcore.sim_plant.plant import Plant


class SimJointIO(JointIO):
    name = "sim"

    def __init__(self, plant: Plant, torque_limit_nm, clock=None):
        super().__init__(torque_limit_nm)
        self.plant = plant
        self.clock = clock if clock is not None and not clock.is_lockstep else None
        self._period_ns = round(plant.period_s * 1e9)
        self._last_read_ns: int | None = None
        self._pending: tuple[float, float] | None = None   # written, not yet integrated
        self._held: tuple[float, float] = (0.0, 0.0)       # the zero-order hold: the last write
        self._sample = None             # taken by between_cycles at the end of the next period
        self._rng_state = None          # the sensor noise generator's state before that sample
        self._enabled = False
        self._seq = 0

    def _start(self) -> None:
        self._pending = None
        self._sample = None
        self._last_read_ns = None
        self._enabled = True

    def between_cycles(self) -> None:
        if self._pending is not None:
            self.plant.step(self._pending)
            self._held, self._pending = self._pending, None
            if self.clock is not None:
                # A read that finds more periods passed takes its own sample: the sensor noise
                # drawn for this one must be drawn again there, as if this one never was.
                self._rng_state = self.plant.rng_state()
            self._sample = self.plant.sample()

    def _read(self) -> Measurement:
        plant = self.plant
        periods = 1
        now = self.clock.release_ns if self.clock is not None else None
        if now is not None:                     # None: no release yet, nothing to count from
            if self._last_read_ns is not None:
                periods = max(1, round((now - self._last_read_ns) / self._period_ns))
            self._last_read_ns = now
        s, self._sample = self._sample, None
        if self._pending is not None:           # written, and no between_cycles since
            self._held, self._pending = self._pending, None
            plant.step(self._held)
            s = None
        elif s is None:                         # no write since the last read (the first)
            periods = 1
        if periods > 1:
            if s is not None:                   # the sample of between_cycles is not the last
                plant.set_rng_state(self._rng_state)
            for _ in range(periods - 1):
                plant.step(self._held)
            s = None
        if s is None:
            s = plant.sample()
        self._seq += 1
        return Measurement(
            seq=self._seq,
            stamp_ns=round(s.t_s * 1e9),
            counts=s.counts,
            position_rad=s.q_meas_rad,
            torque_actual_nm=s.torque_actual_nm,
            status=DRIVE_ENABLED if self._enabled else DRIVE_DISABLED,
            velocity_rad_s=s.qd_rad_s if plant.sensors.ideal else None,
            true_position_rad=s.q_rad,
            true_velocity_rad_s=s.qd_rad_s,
            sample_periods=periods,
        )

    def _write(self, command: Command) -> None:
        self._enabled = command.enable
        self._pending = command.torque_nm if command.enable else (0.0, 0.0)
