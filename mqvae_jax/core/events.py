"""Scalar curves as TensorBoard event files, beside the project's JSON / JSONL records.

The JSONL and JSON files stay the record the report reads; the event files are the same
numbers for standard tools (``tensorboard --logdir RUN``). :class:`ScalarLog` writes them
with tensorboardX; :func:`read_scalars` reads them back without TensorBoard installed (the
TFRecord framing, checksums checked, and the ``Event`` protobuf that tensorboardX ships),
honouring the purge that a resumed run writes.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path
from typing import Iterator, Mapping, Sequence


class ScalarLog:
    """One TensorBoard run folder ``logdir``: ``add(step, {tag: value})``, then ``close()``.

    ``purge_step``: on resume, events of an earlier file at ``step >= purge_step`` are
    discarded by TensorBoard (and by :func:`read_scalars`), so a curve cut back to its last
    checkpoint is not drawn twice. Non-finite values are written as they are (TensorBoard
    shows them as gaps) so the file says what the run saw.
    """

    def __init__(self, logdir, purge_step: int | None = None):
        from tensorboardX import SummaryWriter  # tensorboardX (protobuf, ~0.5 s) loads only when a log is written

        self.logdir = Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        # The nanosecond suffix keeps two writers started in the same second (a quick resume)
        # from sharing a file name, and sorts them in start order.
        self._w = SummaryWriter(logdir=str(self.logdir), purge_step=purge_step, flush_secs=30,
                                filename_suffix=f".{time.time_ns()}")

    def add(self, step: int, scalars: Mapping[str, float]) -> None:
        for tag, v in scalars.items():
            self._w.add_scalar(tag, float(v), global_step=int(step))

    def flush(self) -> None:
        self._w.flush()

    def close(self) -> None:
        self._w.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_curves(logdir, curves: Mapping[str, Sequence[float]], first_step: int = 1) -> Path:
    """Write per-epoch lists ``{tag: [v_1, v_2, ...]}`` (step ``first_step + i``) to ``logdir``."""
    with ScalarLog(logdir) as log:
        n = max((len(v) for v in curves.values()), default=0)
        for i in range(n):
            log.add(first_step + i, {t: v[i] for t, v in curves.items() if i < len(v)})
    return Path(logdir)


def _masked_crc(data: bytes) -> int:
    from tensorboardX.crc32c import crc32c  # tensorboardX (~0.5 s) loads only when event files are read

    x = crc32c(data) & 0xFFFFFFFF
    return (((x >> 15) | (x << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _records(path: Path) -> Iterator[bytes]:
    """The records of one TFRecord file; a record cut short at the end (a kill mid-write) ends it."""
    with open(path, "rb") as f:
        while True:
            head = f.read(12)
            if len(head) < 12:
                return
            (n,), (crc_n,) = struct.unpack("<Q", head[:8]), struct.unpack("<I", head[8:])
            if _masked_crc(head[:8]) != crc_n:
                raise ValueError(f"{path}: corrupt record length at byte {f.tell() - 12}")
            data, tail = f.read(n), f.read(4)
            if len(data) < n or len(tail) < 4:
                return
            if _masked_crc(data) != struct.unpack("<I", tail)[0]:
                raise ValueError(f"{path}: corrupt record at byte {f.tell() - n - 4}")
            yield data


def read_scalars(logdir) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(step, value), ...]}`` of every event file directly in ``logdir`` (in file
    order, the way TensorBoard orders a run's files), with purged steps removed."""
    from tensorboardX.proto.event_pb2 import Event, SessionLog  # tensorboardX (~0.5 s): only reading needs it

    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(Path(logdir).glob("events.out.tfevents.*")):
        for data in _records(path):
            ev = Event()
            ev.ParseFromString(data)
            if ev.HasField("session_log") and ev.session_log.status == SessionLog.START:
                for tag in out:  # a resumed run: forget what came at or after its first step
                    out[tag] = [(s, v) for s, v in out[tag] if s < ev.step]
                continue
            for v in ev.summary.value:
                if v.HasField("simple_value"):
                    out.setdefault(v.tag, []).append((int(ev.step), float(v.simple_value)))
    return out
