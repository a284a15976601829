"""Config sections of the rig: which backend, its link, and the devices' calibrations."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from pneuservo.config.typed import Invalid, spec


@dataclass(frozen=True)
class CanConfig:
    """A python-can bus (passed to can.Bus(**...)) and the protocol's IDs."""

    interface: str = "virtual"
    channel: str = "pneuservo"
    options: dict[str, Any] = field(default_factory=dict)  # extra can.Bus kwargs, e.g. bitrate
    base_id: int = spec(0x100, ge=0, le=0x7FF, doc="first arbitration ID of the protocol")
    node_id: int = spec(0, ge=0, le=15, doc="this rig's node; added to every ID (0: the DBC's own IDs, so stock cantools decodes a log)")
    log_file: str = spec("", doc="record the bus to this python-can log (.log/.asc/.blf); empty = off")


@dataclass(frozen=True)
class E2EConfig:
    """End-to-end protection of the bus frames (hal.protocol.e2e) and how bus trouble is judged."""

    window: int = spec(1000, ge=1, le=1_000_000,
                       doc="a frame's counter may be at most this far ahead of the last one (frames lost in a stall)")
    max_age: float = spec(0.1, gt=0, le=10, unit="s", doc="refuse frames older than this by the sender's clock")
    resync_time: float = spec(0.5, gt=0, le=10, unit="s",
                              doc="without an accepted frame this long, the stream restarts (a sender restart)")
    resync_frames: int = spec(1, ge=1, le=100, doc="consecutive frames that (re)start a stream")
    key_file: str = spec("", doc="shared MAC key (hex, 16..64 bytes) on both sides; empty = CRC only; "
                                 "refused if others may read it")
    max_rx_frames: int = spec(16, ge=4, le=4096,
                              doc="bus frames read per cycle at most: a flood costs this many reads per cycle, "
                                  "and what it leaves the kernel drops (counted as lost sensor frames)")
    fault_time: float = spec(0.05, gt=0, le=10, unit="s",
                             doc="bus errors, or refused frames while sensor frames go missing, this long are a "
                                 "fault (209 BUS_ERROR, 210 E2E_REFUSED)")


@dataclass(frozen=True)
class SerialConfig:
    """A serial link opened with pyserial's serial_for_url (device path, loop://, pty path)."""

    url: str = "loop://"
    baudrate: int = spec(1_000_000, gt=0)


@dataclass(frozen=True)
class RegulatorConfig:
    """Proportional pressure regulator: linear calibration voltage <-> gauge pressure, clamped."""

    v_min: float = spec(0.0, unit="V")
    v_max: float = spec(10.0, unit="V")
    p_min: float = spec(0.0, ge=0, unit="Pa gauge")
    p_max: float = spec(6e5, gt=0, unit="Pa gauge")

    def check(self) -> None:
        if self.v_max <= self.v_min:
            raise Invalid("v_max", "must be greater than v_min")
        if self.p_max <= self.p_min:
            raise Invalid("p_max", "must be greater than p_min")


@dataclass(frozen=True)
class ValveConfig:
    """5/2 valve: its safe position and its switching rule (control.md section 1,
    pneuservo/actuation.py): hysteresis of u around 0, minimum dwell between switchings (never
    below the spool's switching time), and the band of |S1| in which it holds its side at rest.

    The hysteresis is set by the noise that reaches u, so by the estimator (measured on the
    nonlinear plant, MDSC, seeds 0-7, docs/control.md section 1): with the pressure-aided
    estimate 30 kPa, so that a sine's reversal switches the valve once or twice (2-6 a second on
    the 1 Hz sine; 10 kPa gave 56); with the position-only estimate (x3 from the model: the
    Kalman filter, the pressure fallback) 10 kPa, since its loop needs the force reversals
    (30 kPa: sine 0.78 mm RMS instead of 0.56 mm). A dwell of the 5 ms
    spool time (10 ms and more destabilise the loop: the law cannot reverse the force for that
    long); holding inside 0.1 mm at rest (no switching after a 50 mm step with 10 um noise; the
    error stays where the loop left it).
    """

    safe: Literal["A", "B"] = "B"
    hysteresis: float = spec(30000.0, ge=0, unit="Pa",
                             doc="full width of the band of u around 0, with the pressure-aided estimate")
    hysteresis_position_only: float = spec(10000.0, ge=0, unit="Pa",
                                           doc="the same while x3 is the model's (position-only estimate)")
    dwell: float = spec(0.005, ge=0, unit="s", doc="minimum time between two switchings")
    spool_time: float = spec(0.005, ge=0, unit="s", doc="the spool's switching time (data sheet)")
    hold_band: float = spec(1e-4, ge=0, unit="m", doc="|S1| inside which the valve holds its side at rest; 0 = never")

    def band(self, model_x3: bool) -> float:
        """The rule's hysteresis [Pa] for an estimate whose x3 is the model's (or measured)."""
        return self.hysteresis_position_only if model_x3 else self.hysteresis

    @property
    def follow_band(self) -> float:
        """The hysteresis the HAL's valve and the plant follow an applied command with, and
        metrics replay it with: the smaller band, which every applied command clears."""
        return min(self.hysteresis, self.hysteresis_position_only)

    def check(self) -> None:
        if self.dwell < self.spool_time:
            raise Invalid("dwell", f"{self.dwell:g} s is below the spool time {self.spool_time:g} s: "
                          "the valve could be asked to switch before it has moved")


@dataclass(frozen=True)
class PositionConfig:
    """Position sensor: x = scale * reading + offset, valid inside [x_min, x_max]."""

    scale: float = spec(1.0, gt=0, doc="correction factor on the DSP's reading")
    offset: float = spec(0.0, unit="m")
    x_min: float = spec(-0.002, unit="m", doc="readings below are a sensor fault")
    x_max: float = spec(0.302, unit="m", doc="readings above are a sensor fault")

    def check(self) -> None:
        if self.x_max <= self.x_min:
            raise Invalid("x_max", "must be greater than x_min")


@dataclass(frozen=True)
class PressureConfig:
    """Chamber pressure sensors: p = scale * reading + offset [Pa abs], valid inside [p_min, p_max]."""

    scale: float = spec(1.0, gt=0)
    offset: float = spec(0.0, unit="Pa")
    p_min: float = spec(5e4, ge=0, unit="Pa abs", doc="readings below are a sensor fault")
    p_max: float = spec(1.2e6, gt=0, unit="Pa abs", doc="readings above are a sensor fault")

    def check(self) -> None:
        if self.p_max <= self.p_min:
            raise Invalid("p_max", "must be greater than p_min")


@dataclass(frozen=True)
class RigConfig:
    backend: Literal["sim", "can", "serial"] = "sim"
    can: CanConfig = field(default_factory=CanConfig)
    serial: SerialConfig = field(default_factory=SerialConfig)
    regulator: RegulatorConfig = field(default_factory=RegulatorConfig)
    valve: ValveConfig = field(default_factory=ValveConfig)
    position: PositionConfig = field(default_factory=PositionConfig)
    pressure: PressureConfig = field(default_factory=PressureConfig)
    e2e: E2EConfig = field(default_factory=E2EConfig)
    watchdog_timeout: float = spec(0.05, gt=0, le=10, unit="s", doc="DSP puts outputs safe after this")
    sensor_timeout: float = spec(0.02, gt=0, le=10, unit="s",
                                 doc="the rig goes safe and raises when no sensor frame came for this long")
    status_period: float = spec(0.1, gt=0, le=10, unit="s", doc="heartbeat and status period, both ways")
    reboot_time: float = spec(0.05, ge=0, le=10, unit="s", doc="emulated DSP: time spent in BOOT after a reboot")
    overpressure: float = spec(8e5, gt=0, unit="Pa abs",
                               doc="the DSP's pressure switch: a chamber reading above it puts the DSP in FAULT")
