"""Byte-level fault injection on the emulator's line (after pymodbus ``NullModem.set_manipulator``).

:class:`LineFaults` transforms the controller's outgoing bytes before they
go on the (paced) line and decides whether incoming bytes are heard:

* ``split_bytes`` -- send output in pieces of at most this many bytes, each a
  separate write ``split_gap_s`` apart (a driver must reassemble lines).
* ``delay_s`` -- hold every output chunk this long before sending it.
* ``drop_rate`` / ``garble_rate`` / ``repeat_rate`` -- lose / replace /
  send twice each output byte with this probability (seeded
  ``random.Random(seed)``: reproducible).
* ``mute`` -- stop answering: input is read and thrown away, nothing is sent
  (a hung controller or a cut TX wire).
* one-shot rules: :meth:`drop_next` / :meth:`garble_next` remove or replace
  the next occurrence of a byte pattern in the output (deterministic faults
  for tests: "lose the next prompt", "garble the next Done.").
* a manipulator: any ``Callable[[bytes], list[bytes]]`` applied last to each
  output chunk, returning the chunks to write.
* the host-to-controller direction: ``input_drop_rate`` /
  ``input_garble_rate`` lose / replace each byte the host sends with this
  probability before the controller hears it (a seeded generator of its own,
  so output faults do not shift input faults), and the one-shot
  :meth:`garble_next_input` (``b"SETPV W[11] 1 5"`` -> ``b"SETPV W[11] 1 6"``:
  the controller stores a digit the host never sent); ``input_repeat_rate``
  (a byte heard twice); ``input_manipulator``,
  any ``Callable[[bytes], bytes]`` applied last to what the host sent.

A garbled byte is replaced by a printable ASCII character (32..126) other
than itself: line noise on a real 8N1 line also makes control characters,
which the controller reads as a broken line; the printable ones are the
worst case for a parser, since they can form valid tokens.

What it does not model: framing/parity errors and break conditions (a pty
has no UART), modem lines (DTR/RTS/CTS), partial unplugging.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass, field

from sim_backend.errors import SimConfigError

Manipulator = Callable[[bytes], list[bytes]]


@dataclass
class _OneShot:
    pattern: bytes
    replacement: bytes


@dataclass
class LineFaults:
    """The faults currently applied to the line (mutate through the controller's lock)."""

    split_bytes: int | None = None
    split_gap_s: float = 0.002
    delay_s: float = 0.0
    drop_rate: float = 0.0
    garble_rate: float = 0.0
    repeat_rate: float = 0.0
    mute: bool = False
    seed: int = 0
    manipulator: Manipulator | None = None
    input_drop_rate: float = 0.0
    input_garble_rate: float = 0.0
    input_repeat_rate: float = 0.0
    input_manipulator: Callable[[bytes], bytes] | None = None
    _one_shots: list[_OneShot] = field(default_factory=list)
    _input_shots: list[_OneShot] = field(default_factory=list)
    _held: bytearray = field(default_factory=bytearray)
    _rng: random.Random = field(default_factory=random.Random)
    _input_rng: random.Random = field(default_factory=random.Random)

    def __post_init__(self) -> None:
        self.validate()
        self.reseed(self.seed)

    def reseed(self, seed: int) -> None:
        """Restart both generators from ``seed`` (output and input faults repeat)."""
        self.seed = seed
        self._rng.seed(seed)
        self._input_rng.seed(seed + 0x5EED)

    def validate(self) -> None:
        """Raise :class:`SimConfigError` naming a field with an invalid value."""
        if self.split_bytes is not None and self.split_bytes < 1:
            raise SimConfigError(f"split_bytes = {self.split_bytes} must be >= 1 or None")
        for name in ("split_gap_s", "delay_s"):
            value = getattr(self, name)
            if not 0.0 <= value <= 60.0:
                raise SimConfigError(f"{name} = {value} must be within 0..60 s")
        for name in (
            "drop_rate",
            "garble_rate",
            "repeat_rate",
            "input_drop_rate",
            "input_garble_rate",
            "input_repeat_rate",
        ):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise SimConfigError(f"{name} = {value} must be within 0..1")

    def reset(self) -> None:
        """Remove every fault."""
        self.split_bytes = None
        self.delay_s = 0.0
        self.drop_rate = 0.0
        self.garble_rate = 0.0
        self.repeat_rate = 0.0
        self.mute = False
        self.manipulator = None
        self.input_drop_rate = 0.0
        self.input_garble_rate = 0.0
        self.input_repeat_rate = 0.0
        self.input_manipulator = None
        self._one_shots.clear()
        self._input_shots.clear()
        self._held.clear()

    def drop_next(self, pattern: bytes) -> None:
        """Remove the next occurrence of ``pattern`` from the output."""
        self.garble_next(pattern, b"")

    def garble_next(self, pattern: bytes, replacement: bytes) -> None:
        """Replace the next occurrence of ``pattern`` in the output by ``replacement``."""
        if not pattern:
            raise SimConfigError("pattern must not be empty")
        self._one_shots.append(_OneShot(pattern, replacement))

    def garble_next_input(self, pattern: bytes, replacement: bytes) -> None:
        """Replace the next occurrence of ``pattern`` in what the host sends by ``replacement``.

        The pattern must arrive within one read of the line (the emulator reads a
        few bytes at a time at 9600 baud): rules are matched against the bytes
        heard since the last line end, so a pattern within one command line works.
        """
        if not pattern:
            raise SimConfigError("pattern must not be empty")
        self._input_shots.append(_OneShot(pattern, replacement))

    @property
    def pending_one_shots(self) -> int:
        """One-shot rules not yet triggered (both directions)."""
        return len(self._one_shots) + len(self._input_shots)

    def apply_input(self, data: bytes) -> bytes:
        """What the controller hears of ``data``, the bytes the host sent.

        While a one-shot input rule is pending, bytes are held until a CR ends
        the line (so a pattern split across reads still matches): whole lines
        are released, or everything held once it grows beyond 256 bytes.
        """
        if self._input_shots or self._held:
            self._held += data
            end = self._held.rfind(b"\r") + 1
            if not end and len(self._held) <= 256:
                return b""
            end = end or len(self._held)
            data, self._held = bytes(self._held[:end]), self._held[end:]
            for rule in list(self._input_shots):
                at = data.find(rule.pattern)
                if at >= 0:
                    data = data[:at] + rule.replacement + data[at + len(rule.pattern) :]
                    self._input_shots.remove(rule)
        if self.input_drop_rate or self.input_garble_rate or self.input_repeat_rate:
            out = bytearray()
            for byte in data:
                if self._input_rng.random() < self.input_drop_rate:
                    continue
                if self._input_rng.random() < self.input_garble_rate:
                    byte = _other_printable(self._input_rng, byte)
                out.append(byte)
                if self.input_repeat_rate and self._input_rng.random() < self.input_repeat_rate:
                    out.append(byte)
            data = bytes(out)
        if self.input_manipulator is not None:
            data = self.input_manipulator(data)
        return data

    def apply(self, data: bytes) -> list[bytes]:
        """The chunks to send for controller output ``data`` (possibly none)."""
        if self.mute or not data:
            return []
        for rule in list(self._one_shots):
            at = data.find(rule.pattern)
            if at >= 0:
                data = data[:at] + rule.replacement + data[at + len(rule.pattern) :]
                self._one_shots.remove(rule)
        if self.drop_rate or self.garble_rate or self.repeat_rate:
            out = bytearray()
            for byte in data:
                if self._rng.random() < self.drop_rate:
                    continue
                if self._rng.random() < self.garble_rate:
                    byte = _other_printable(self._rng, byte)
                out.append(byte)
                if self.repeat_rate and self._rng.random() < self.repeat_rate:
                    out.append(byte)
            data = bytes(out)
        if self.split_bytes is not None:
            chunks = [data[i : i + self.split_bytes] for i in range(0, len(data), self.split_bytes)]
        else:
            chunks = [data] if data else []
        if self.manipulator is not None:
            chunks = [piece for chunk in chunks for piece in self.manipulator(chunk)]
        return [c for c in chunks if c]


def _other_printable(rng: random.Random, byte: int) -> int:
    """A printable ASCII byte (32..126) other than ``byte``."""
    value = rng.randrange(32, 126)
    return value + 1 if value >= byte else value
