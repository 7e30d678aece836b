"""The python-can IO plug-in for ``.mcap``: the HIL recording format for any python-can tool.

With the entry points of ``pyproject.toml`` (groups ``can.io.message_writer`` and
``can.io.message_reader``, name ``.mcap``) python-can picks these classes by file suffix:
``can.Logger("x.mcap")`` and ``python -m can.logger -f x.mcap`` write through
:class:`MCAPWriter`, ``can.LogReader("x.mcap")`` and ``python -m can.player x.mcap`` read through
:class:`MCAPReader`. The file is the one :class:`hil.recorder.Recorder` writes: frames on
``/can/frames`` and, by default, the packaged DBC's decoded signals on ``/can/decoded/...``.

Writer options are keyword arguments: ``dbc`` (path of the DBC to decode with, default the
packaged ``vehicle.dbc``), ``decode`` (false: frames only), ``chunk_size_bytes``,
``flush_interval_s``, ``compression`` (see :class:`hil.recorder.RecorderConfig`). On the
``can.logger`` command line they are written with dashes, which python-can turns into
underscores (it refuses underscores there): ``--chunk-size-bytes=65536 --compression=lz4``.
``append`` must be false: an MCAP file ends with its summary and cannot be appended to.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import can
from can.io.generic import MessageReader, MessageWriter

from dbc.codec import load_database
from hil.mcap_reader import CLOCKS, iter_frames
from hil.recorder import Recorder, RecorderConfig

_WRITER_OPTIONS = ("append", "dbc", "decode", "chunk_size_bytes", "flush_interval_s",
                   "compression")


class MCAPWriter(MessageWriter):
    """python-can :class:`~can.io.generic.MessageWriter` for ``.mcap`` (a :class:`Recorder`).

    ``file`` is a path or a binary stream; python-can closes what it opened, so a stream given
    here is closed by :meth:`stop` as python-can's own binary writers do.
    """

    def __init__(self, file: str | Path | IO[bytes], **kwargs: Any) -> None:
        unknown = sorted(set(kwargs) - set(_WRITER_OPTIONS))
        if unknown:
            raise TypeError(f"MCAPWriter: unknown options {unknown} (known: "
                            f"{', '.join(_WRITER_OPTIONS)})")
        if kwargs.get("append", False):
            raise ValueError("MCAPWriter: an MCAP file cannot be appended to (append=True); "
                             "record to a new file")
        decode = kwargs.get("decode", True)
        if not isinstance(decode, bool):
            raise ValueError(f"MCAPWriter: decode = {decode!r} must be true or false")
        dbc = kwargs.get("dbc")
        if dbc is not None and not isinstance(dbc, str | Path):
            raise ValueError(f"MCAPWriter: dbc = {dbc!r} must be a path")
        config = RecorderConfig(**{k: kwargs[k] for k in
                                   ("chunk_size_bytes", "flush_interval_s", "compression")
                                   if k in kwargs})
        db = load_database(dbc) if decode else None
        self._stream = file if not isinstance(file, str | Path) else None
        self._recorder = Recorder(file, db, config=config)

    @property
    def recorder(self) -> Recorder:
        """The recorder behind this writer (its counts, its typed topics)."""
        return self._recorder

    def on_message_received(self, msg: can.Message) -> None:
        self._recorder.on_message_received(msg)

    def stop(self) -> None:
        self._recorder.close()
        if self._stream is not None:
            self._stream.close()


class MCAPReader(MessageReader):
    """python-can :class:`~can.io.generic.MessageReader` for ``.mcap``: the ``/can/frames``.

    Iterating yields every frame in file order; a file cut short (the recorder killed) yields
    every complete chunk and ends, logging a warning. ``strict=True`` raises
    :class:`hil.mcap_reader.TruncatedRecordingError` at the end of such a file instead. The time
    stamps are the log times as written (``clock="recorded"``: a lockstep run's carry the day
    it ran, :mod:`hil.mcap_format`); ``clock="run"`` reads a lockstep run's own clock.
    """

    def __init__(self, file: str | Path | IO[bytes], **kwargs: Any) -> None:
        unknown = sorted(set(kwargs) - {"strict", "clock"})
        if unknown:
            raise TypeError(f"MCAPReader: unknown options {unknown} (known: strict, clock)")
        strict = kwargs.get("strict", False)
        if not isinstance(strict, bool):
            raise ValueError(f"MCAPReader: strict = {strict!r} must be true or false")
        clock = kwargs.get("clock", "recorded")
        if clock not in CLOCKS:
            raise ValueError(f"MCAPReader: clock = {clock!r} must be one of {', '.join(CLOCKS)}")
        self._strict, self._clock = strict, clock
        if isinstance(file, str | Path):
            self._file: IO[bytes] = Path(file).open("rb")  # noqa: SIM115 (closed in stop)
        else:
            self._file = file

    def __iter__(self) -> Iterator[can.Message]:
        yield from iter_frames(self._file, strict=self._strict, clock=self._clock)

    def stop(self) -> None:
        self._file.close()
