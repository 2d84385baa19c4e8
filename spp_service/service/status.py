"""The ``status`` reply of a robot (docs/design.md §8), from what the service knows."""

from __future__ import annotations

from collections.abc import Sequence

from spp_service.service.journal import JobRecord
from spp_service.wire import messages as msg


def status_payload(
    *,
    state: msg.RobotState | None,
    queue: Sequence[JobRecord],
    estopped: bool,
    estop_reason: str | None,
    tick: msg.TickStats | None,
    serial_last: tuple[int, float],
    fault: str | None,
    certificate: Sequence[msg.CertificateRow] = (),
) -> bytes:
    """The reply: latest state, active job, queue (active first), e-stop, tick, fault,
    and the live certificate check per strategy.

    ``serial_last`` is the bytes and seconds the last tick used on the line.
    """
    entries = tuple(
        msg.QueueEntry(job_id=r.job_id, pick=r.pick, place=r.place, status=r.status) for r in queue
    )
    active = next((e for e in entries if e.status is msg.JobStatus.ACTIVE), None)
    if tick is not None:
        tick = tick.model_copy(
            update={"serial_bytes_last": serial_last[0], "serial_s_last": serial_last[1]}
        )
    reply = msg.StatusReply(
        state=state,
        active=active,
        queue=entries,
        estop=estopped,
        estop_reason=estop_reason,
        tick=tick,
        fault=fault,
        certificate=tuple(certificate),
    )
    return msg.encode(reply)


#: Jobs listed in a bounded status reply (docs/design.md §8); ``queue_total`` counts all.
STATUS_QUEUE_MAX = 20
#: Certificate rows kept in a status reply at most.
STATUS_CERTIFICATE_MAX = 32
#: Longest fault or e-stop reason carried, characters.
STATUS_TEXT_MAX = 500


def _clip(text: str | None) -> str | None:
    if text is None or len(text) <= STATUS_TEXT_MAX:
        return text
    return text[: STATUS_TEXT_MAX - 1] + "…"


def bounded_status(
    *,
    state: msg.RobotState | None,
    queue: Sequence[msg.QueueEntry],
    estopped: bool,
    estop_reason: str | None,
    tick: msg.TickStats | None,
    fault: str | None,
    certificate: Sequence[msg.CertificateRow] = (),
    estop_by: str | None = None,
    queue_total: int | None = None,
) -> bytes:
    """The status reply of fixed maximum size: the first :data:`STATUS_QUEUE_MAX` jobs
    (active first), ``queue_total`` and ``queue_truncated``, texts clipped, at most
    :data:`STATUS_CERTIFICATE_MAX` certificate rows; always under
    :data:`~spp_service.wire.messages.MAX_PAYLOAD_BYTES` (the certificate is left out
    when it alone would pass that). ``queue_total``: the whole queue's length when
    ``queue`` holds only its head (default: ``len(queue)``)."""
    entries = tuple(queue[:STATUS_QUEUE_MAX])
    total = len(queue) if queue_total is None else max(queue_total, len(queue))
    active = next((e for e in entries if e.status is msg.JobStatus.ACTIVE), None)
    reply = msg.StatusReply(
        state=state,
        active=active,
        queue=entries,
        estop=estopped,
        estop_reason=_clip(estop_reason),
        estop_by=_clip(estop_by),
        tick=tick,
        fault=_clip(fault),
        certificate=tuple(certificate[:STATUS_CERTIFICATE_MAX]),
        queue_total=total,
        queue_truncated=total > len(entries),
    )
    payload = msg.encode(reply)
    if len(payload) >= msg.MAX_PAYLOAD_BYTES:
        payload = msg.encode(reply.model_copy(update={"certificate": ()}))
    return payload
