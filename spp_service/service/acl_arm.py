"""The service's :class:`~spp_service.service.arm.Arm` over the Scorbot ACL driver.

A thin adapter: the ``[serial]`` section of the service config becomes a
``scorbot_acl`` :class:`~scorbot_acl.config.DriverConfig` (baud, flow
control, reply timeout, calibration, tick period for the line budget), every
driver error (:class:`~scorbot_acl.errors.AclError`) and every fault the
driver reports (impact, servo off, link lost, no answer, controller
restarted) becomes an :class:`~spp_service.service.arm.ArmFaultError` whose text
says what happened, including the controller's last lines.

A controller that is not homed (its banner seen at connect, its points lost,
it said so) makes every move raise ``ArmFaultError(kind="controller_restarted"
or "not_homed", latched=True, needs_home=True)``, whatever the servo state,
until a home; :meth:`AclArm.open` says so in :attr:`Opened.needs_home`.

The driver's own reconnection is switched off: after a fault the service
closes this arm and opens a new one (:mod:`spp_service.service.app`), so
there is one place that decides when to try again, and the servo is turned
on only where the service asks (at start and on an operator's reset).

:meth:`AclArm.stop` is the e-stop's path: the service abandons the exchange
in flight first (cancels the task that waits on it), so the driver's lock is
free and ``A`` goes out at once.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Awaitable
from typing import TypeVar

import numpy as np
from scorbot_acl.config import DriverConfig
from scorbot_acl.driver import ScorbotDriver
from scorbot_acl.errors import AclError, ArmFaulted, WaypointGap
from scorbot_acl.units import AngleConvention, AxisCalibration, Calibration

from spp_service.errors import ConfigError
from spp_service.service.arm import (
    NEEDS_HOME_KINDS,
    ArmFaultError,
    Array,
    Opened,
    Reading,
    WaypointSkippedError,
)
from spp_service.service.config import SerialConfig

T = TypeVar("T")


def driver_config(
    serial: SerialConfig, tick_period_s: float, angles: AngleConvention = "relative"
) -> DriverConfig:
    """The ACL driver options of a service config; ConfigError if the driver refuses one.

    ``angles`` is the cell's joint convention (the radians the planner speaks);
    the encoders count relative joint angles, and the driver converts.
    """
    cal = serial.calibration
    try:
        calibration = Calibration(
            axes=tuple(  # type: ignore[arg-type]
                AxisCalibration(counts_per_deg=c, zero_offset_counts=float(z), sign=s)  # type: ignore[arg-type]
                for c, z, s in zip(cal.counts_per_deg, cal.zero_counts, cal.signs, strict=True)
            ),
            angles=angles,
        )
        return DriverConfig(
            baud=serial.baud,
            flow_control=serial.flow_control,
            calibration=calibration,
            timeout_s=serial.timeout_s,
            tick_period_s=tick_period_s,
            auto_reconnect=False,
        )
    except ValueError as exc:  # pydantic ValidationError is a ValueError
        raise ConfigError(f"serial: the ACL driver refuses these settings: {exc}") from exc


class AclArm:
    """One ACL controller on ``serial.port`` (any pyserial URL)."""

    def __init__(
        self, serial: SerialConfig, tick_period_s: float, angles: AngleConvention = "relative"
    ) -> None:
        self._serial = serial
        self._config = driver_config(serial, tick_period_s, angles)
        self._driver = ScorbotDriver(serial.port, config=self._config)
        self._bytes_seen = 0
        self._io_s = 0.0

    async def _call(self, what: str, awaitable: Awaitable[T]) -> T:
        start = time.perf_counter()
        try:
            result = await awaitable
        except WaypointGap as exc:  # no fault: the position is to be confirmed first
            raise WaypointSkippedError(f"{what}: {exc.message}") from exc
        except ArmFaulted as exc:  # refused, nothing sent: the refusal's own fault
            raise ArmFaultError(
                f"{what}: {exc}",
                exc.fault.kind,
                exc.fault.latched,
                needs_home=self._needs_home(exc.fault.kind),
            ) from exc
        except AclError as exc:
            fault = self._driver.fault
            if fault is None:
                raise ArmFaultError(f"{what}: {exc}", needs_home=self._driver.needs_home) from exc
            # a fault the driver latched says why first (garbled, no answer, ...), the
            # exchange that met it after
            text = f"{what}: {fault.kind}: {fault.detail} ({exc})" if fault.latched else None
            raise ArmFaultError(
                text or f"{what}: {exc}",
                fault.kind,
                fault.latched,
                needs_home=self._needs_home(fault.kind),
            ) from exc
        finally:
            self._io_s += time.perf_counter() - start
        fault = self._driver.fault
        if fault is not None:
            line = f" ({fault.line})" if fault.line else ""
            raise ArmFaultError(
                f"{what}: {fault.kind}: {fault.detail}{line}",
                fault.kind,
                fault.latched,
                needs_home=self._needs_home(fault.kind),
            )
        return result

    def _needs_home(self, kind: str | None) -> bool:
        """The driver knows the controller is not homed, or the kind says so."""
        return self._driver.needs_home or kind in NEEDS_HOME_KINDS

    async def open(self, servo_on: bool, home: bool) -> Opened:
        # moves queued before a link loss (or by a killed predecessor) must not run on:
        # the A is the first thing written on the new link, then confirmed
        await self._call(f"connect {self._serial.port}", self._driver.connect(abort_first=True))
        await self._call("abort", self._driver.abort())
        driver = self._driver
        evidence = tuple(
            name
            for name, seen in (
                ("banner", driver.banner_seen),
                ("points_created", driver.points_created),
                ("not_homed", driver.needs_home),
            )
            if seen
        )
        if servo_on:
            await self._call("servo on", driver.servo(True))
        if home:
            await self._call("home", driver.home())
        return Opened(
            await self.read(),
            restarted=driver.banner_seen or driver.points_created,
            needs_home=driver.needs_home,
            evidence=evidence,
        )

    async def close(self) -> None:
        with contextlib.suppress(AclError):  # closing a line that is already gone
            await self._driver.close()

    async def read(self) -> Reading:
        reading = await self._call("read joints", self._driver.read_joints())
        return Reading(np.asarray(reading.q, dtype=np.float64), reading.stamp)

    async def move(self, q: Array, duration_s: float) -> Reading | None:
        waypoint = [float(v) for v in np.asarray(q, dtype=np.float64).reshape(5)]
        reading = await self._call("waypoint", self._driver.send_waypoint(waypoint, duration_s))
        if reading is None:
            reading = self._driver.joints  # the latest background read-back, if any
        if reading is None:
            return None
        return Reading(np.asarray(reading.q, dtype=np.float64), reading.stamp)

    async def grip(self, closed: bool) -> None:
        await self._call(
            "close gripper" if closed else "open gripper", self._driver.gripper(open=not closed)
        )

    async def stop(self) -> None:
        await self._call("abort", self._driver.abort())

    def stop_now(self) -> None:
        self._driver.abort_now()

    def take_usage(self) -> tuple[int, float]:
        stats = self._driver.stats
        total = stats.total_bytes_out + stats.total_bytes_in
        used = total - self._bytes_seen
        self._bytes_seen = total
        seconds, self._io_s = self._io_s, 0.0
        return used, seconds
