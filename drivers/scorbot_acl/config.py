"""Options of the ACL driver (pydantic, validated before any port opens)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from scorbot_acl.errors import AclValueError
from scorbot_acl.units import DEFAULT_CALIBRATION, Calibration

_NAME = r"^[A-Za-z][A-Za-z0-9_]{0,9}$"


class DriverConfig(BaseModel):
    """How the driver talks to the controller. Units are in the field names."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    baud: int = Field(default=9600, ge=300, le=4_000_000, description="line rate, 8N1")
    flow_control: Literal["none", "xonxoff"] = Field(
        default="none", description="software flow control (docs/design.md §7: none by default)"
    )
    calibration: Calibration = Field(
        default=DEFAULT_CALIBRATION, description="counts <-> radians per axis (units.py)"
    )
    timeout_s: float = Field(
        default=1.0,
        gt=0,
        le=60,
        description="reply timeout of an exchange, on top of the time its bytes need on the line",
    )
    home_timeout_s: float = Field(default=120.0, gt=0, le=3600, description="HOME reply timeout")
    move_timeout_s: float = Field(
        default=60.0, gt=0, le=3600, description="move_to arrival timeout on top of its duration"
    )
    connect_timeout_s: float = Field(
        default=5.0, gt=0, le=600, description="time to sync with the prompt at connect"
    )
    tick_period_s: float = Field(
        default=0.2, gt=0, le=10, description="streaming tick: the byte budget is per tick"
    )
    budget_fraction: float = Field(
        default=0.8, gt=0, le=1, description="share of the line's capacity a tick may use"
    )
    point_name: str = Field(
        default="W",
        pattern=_NAME,
        description="ACL vector holding the ring of waypoints (DIMP name[ring_size]; if the "
        "controller already has a shorter vector of this name, choose another name)",
    )
    ring_size: int = Field(
        default=4, ge=2, le=9, description="waypoint slots (one digit keeps commands short)"
    )
    move_point: str = Field(default="SPPM", pattern=_NAME, description="ACL point used by move_to")
    read_every: int = Field(
        default=2,
        ge=1,
        le=10,
        description="LISTPV POSITION every n-th streamed tick when the tick reads no slot "
        "back (the arm stands or the ring holds the waypoint)",
    )
    read_every_verifying: int = Field(
        default=4,
        ge=1,
        le=10,
        description="LISTPV POSITION at least every n-th streamed tick while the ticks read "
        "their slots back (five SETPVs and a read-back fill most of the line towards the "
        "host: a reading every other tick would overfill it)",
    )
    pipeline: bool = Field(
        default=True,
        description="send a tick's commands in one write (the controller buffers input); "
        "False waits for each prompt",
    )
    retries: int = Field(
        default=3,
        ge=0,
        le=10,
        description="retries of idempotent exchanges after a timeout or "
        "a garbled reply (never of MOVE)",
    )
    faulted_after_timeouts: int = Field(
        default=2, ge=1, le=100, description="consecutive timeouts that report the arm faulted"
    )
    write_ahead_bytes: int = Field(
        default=12,
        ge=1,
        le=65536,
        description="bytes handed to the OS ahead of the line at most: an abort waits behind "
        "no more than these (12 bytes: 12.5 ms at 9600 baud)",
    )
    garbled_fault_after: int = Field(
        default=24,
        ge=1,
        le=1000,
        description="garbled replies (each clean one takes garbled_credit off) that latch a "
        "'garbled' fault",
    )
    verify_attempts: int = Field(
        default=6,
        ge=1,
        le=20,
        description="tries to store a waypoint and read it back (LISTPV of the slot) before the "
        "tick gives up without a MOVE",
    )
    stall_s: float = Field(
        default=0.12,
        gt=0,
        le=60,
        description="a prompt reply (everything but HOME) with no byte for this long after its "
        "command went out is lost (a garbled prompt or line end): resync at once instead of "
        "waiting for the reply timeout",
    )
    garbled_credit: float = Field(
        default=1.0,
        ge=0,
        le=1000,
        description="each clean reply takes this much off the garbled count; 'garbled' latches "
        "when the count reaches garbled_fault_after (a line that garbles more than it answers)",
    )
    max_joint_speed_deg_s: float = Field(
        default=360.0,
        gt=0,
        le=10_000,
        description="no joint moves faster: a reading further from the last one than this "
        "speed (plus jump_margin_deg) allows is held until the next reading agrees with it "
        "(an encoder jump: the controller restarted) or with the last one (garbled digits)",
    )
    jump_margin_deg: float = Field(
        default=5.0, ge=0, le=360, description="slack of the jump check per axis (degrees)"
    )
    pause_gap_s: float = Field(
        default=0.25,
        gt=0,
        le=60,
        description="a wait that ends this much later than asked is a pause of the process "
        "(SIGSTOP, a stalled loop, a clock jump): not counted toward the reply timeout",
    )
    auto_reconnect: bool = Field(
        default=True,
        description="reconnect on the next call after the link was lost (no CON, no HOME; "
        "latched faults stay)",
    )
    reconnect_attempts: int = Field(default=5, ge=1, le=1000, description="per reconnect")
    backoff_initial_s: float = Field(default=0.1, gt=0, le=60, description="first retry delay")
    backoff_max_s: float = Field(default=2.0, gt=0, le=600, description="backoff cap")
    owed_abort_retry_s: float = Field(
        default=0.01,
        gt=0,
        le=1.0,
        description="while an abort is owed (the link down), a reconnect tries the port "
        "again after this long instead of backing off: the A goes out the moment the "
        "port opens (a failed open of a missing device costs microseconds)",
    )

    @field_validator("point_name", "move_point")
    @classmethod
    def _upper(cls, value: str) -> str:
        return value.upper()

    @property
    def xonxoff(self) -> bool:
        """True when XON/XOFF flow control is on."""
        return self.flow_control == "xonxoff"

    @property
    def byte_s(self) -> float:
        """Seconds one byte takes on the line (8N1: 10 bits)."""
        return 10.0 / self.baud

    @property
    def tick_capacity_bytes(self) -> float:
        """Bytes the line carries in one tick, each way (192 at 9600 baud and 0.2 s)."""
        return self.tick_period_s / self.byte_s

    @classmethod
    def from_file(cls, path: str | Path) -> DriverConfig:
        """Load a JSON file of these fields.

        Raises:
            AclValueError: unreadable or invalid (names the field).
        """
        try:
            return cls.model_validate_json(Path(path).read_text(encoding="utf-8"))
        except OSError as exc:
            raise AclValueError(f"driver config {str(path)!r} cannot be read: {exc}") from exc
        except ValidationError as exc:
            raise AclValueError(f"driver config {str(path)!r} is invalid: {exc}") from exc
