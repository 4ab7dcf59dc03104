"""Run recorder: every cycle to disk, never blocking the loop, nothing lost.

The loop hands each row (a tuple of floats/ints/str) to :meth:`Recorder.record`,
which pickles it (about 1 µs) and appends it to a non-blocking pipe to a writer
*process*.  The writer writes CSV with the :mod:`csv` module (RFC 4180 quoting: a
value with a comma, a quote or a line break is quoted, so an event's detail text
cannot break its row), floats as ``repr`` (bit-exact on reading back), and
flushes after every batch it reads.  :func:`read_csv_rows` reads them back.  A separate process keeps the
formatting and the file I/O off the loop's GIL, and makes the recording
survive a SIGKILL of the loop: what reached the pipe is written when the
writer sees end-of-file.  If the pipe is full, rows wait in memory and go out
on the next cycle; they are never dropped.

A failure of the writer (a full disk, a vanished directory) is reported by
:attr:`Recorder.error` so the watchdog can stop the robot.
"""

from __future__ import annotations

import csv
import errno
import io
import json
import os
import pickle
import select
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

_LENGTH = struct.Struct("<I")
_MAX_FRAME = 1 << 20
# The writer reads the pipe this often; it holds 64 KiB (> 100 cycles of rows at 1 kHz).
_POLL_S = 0.002


class RecorderError(RuntimeError):
    """The run directory cannot be used, or the writer failed."""


@dataclass(frozen=True)
class StreamSpec:
    """One CSV file of the run: its file name and header."""
    filename: str
    columns: tuple[str, ...]


def prepare_run_dir(path: Path) -> Path:
    """Create ``path`` for a new run; refuse an existing non-empty directory (never overwrite)."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise RecorderError(f"run directory {path} exists and is not a directory")
        if any(path.iterdir()):
            raise RecorderError(f"run directory {path} already holds a run; choose another --out "
                                "(runs are never overwritten)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecorderError(f"cannot create run directory {path}: {exc.strerror}") from None
    return path


class Recorder:
    """Streams rows to CSV files in ``run_dir`` through a writer process."""

    def __init__(self, run_dir: Path, streams: Sequence[StreamSpec]):
        self.run_dir = Path(run_dir)
        self.streams = tuple(streams)
        self.rows_recorded = [0] * len(self.streams)
        self._pending = bytearray()
        self._error: str | None = None
        read_fd, self._write_fd = os.pipe()
        spec = json.dumps({"run_dir": str(self.run_dir),
                           "streams": [[s.filename, list(s.columns)] for s in self.streams]})
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "athena_hil.shell.recorder", spec, str(read_fd)],
                pass_fds=(read_fd,), stdout=subprocess.PIPE, stdin=subprocess.DEVNULL,
                start_new_session=True)  # Ctrl-C goes to the loop, which then closes us
        finally:
            os.close(read_fd)
        os.set_blocking(self._write_fd, False)
        os.set_blocking(self._proc.stdout.fileno(), False)
        self._status = b""
        # A zero-timeout poll is cheaper than a read that raises BlockingIOError (the usual case).
        self._status_poll = select.poll()
        self._status_poll.register(self._proc.stdout.fileno(), select.POLLIN)

    @property
    def writer_pid(self) -> int:
        """The writer process's pid (the real-time settings keep it off the loop's core)."""
        return self._proc.pid

    @property
    def error(self) -> str | None:
        """A writer failure (e.g. disk full), or None.  Cheap; the loop polls it each cycle."""
        if self._error is None:
            self._read_status()
        return self._error

    def record(self, stream: int, row: tuple) -> None:
        """Queue one row of stream ``stream`` and write what is queued; never blocks."""
        self.queue(stream, row)
        self._push()

    def queue(self, stream: int, row: tuple) -> None:
        """Queue one row of stream ``stream`` without writing it: :meth:`flush` writes the
        rows queued since (the loop queues a cycle's rows and flushes once per cycle)."""
        frame = pickle.dumps((stream, row), protocol=pickle.HIGHEST_PROTOCOL)
        self._pending += _LENGTH.pack(len(frame))
        self._pending += frame
        self.rows_recorded[stream] += 1

    def flush(self) -> None:
        """Write the queued rows to the pipe, as far as it takes them; never blocks."""
        self._push()

    def _push(self) -> None:
        if not self._pending:
            return
        try:
            n = os.write(self._write_fd, self._pending)
        except BlockingIOError:
            return  # pipe full: keep the rows, try on the next cycle
        except BrokenPipeError:
            self._error = self._error or "recorder writer process died"
            return
        del self._pending[:n]

    def _read_status(self) -> None:
        if not self._status_poll.poll(0):
            chunk = None          # nothing to read (data, end of file and errors all poll ready)
        else:
            try:
                chunk = os.read(self._proc.stdout.fileno(), 1 << 12)
            except BlockingIOError:
                chunk = None
            except (OSError, ValueError):
                chunk = b""
        if chunk:
            self._status += chunk
            for line in self._status.split(b"\n"):
                if line.startswith(b"error "):
                    self._error = line[6:].decode(errors="replace")
        # None: nothing to read, the writer is alive; b"": end of file, it has exited
        # (only then is waitpid worth its system call).
        if self._error is None and chunk == b"" and self._proc.poll() is not None:
            self._error = f"recorder writer process exited early (code {self._proc.returncode})"

    def close(self, timeout_s: float = 30.0) -> dict:
        """Flush everything, stop the writer, and return rows written per file."""
        os.set_blocking(self._write_fd, True)
        try:
            if self._pending:
                os.write(self._write_fd, self._pending)
                self._pending.clear()
        except BrokenPipeError:
            pass
        os.close(self._write_fd)
        try:
            out, _ = self._proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            out, _ = self._proc.communicate()
        self._status += out or b""
        written = [0] * len(self.streams)
        for line in self._status.split(b"\n"):
            if line.startswith(b"error ") and self._error is None:
                self._error = line[6:].decode(errors="replace")
            elif line.startswith(b"written "):
                written = json.loads(line[8:])
        return {"rows_recorded": list(self.rows_recorded), "rows_written": written,
                "records_lost": sum(self.rows_recorded) - sum(written), "error": self._error}


def read_csv_rows(path: Path, required: Sequence[str]) -> tuple[list[str], list[dict[str, str]]]:
    """Read a recorded CSV strictly; a missing file, missing columns, a ragged row or bad
    quoting raise RecorderError naming the file and the line.

    Quoted values may hold commas, quotes and line breaks.  The last record of a run
    killed mid-write may be cut short (no final line break, or an open quote at the
    end of the file); that one record is dropped.
    """
    path = Path(path)
    try:
        with path.open(encoding="utf-8", newline="") as f:   # line breaks in values stay as written
            text = f.read()
    except FileNotFoundError:
        raise RecorderError(f"{path}: file not found") from None
    except UnicodeDecodeError as exc:
        raise RecorderError(f"{path}: not a text file (binary or not UTF-8: byte "
                            f"0x{exc.object[exc.start]:02x} at offset {exc.start}), expected a "
                            "CSV record") from None
    except OSError as exc:
        raise RecorderError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if not text:
        raise RecorderError(f"{path}: empty file, expected a header row")
    records, open_quote = _csv_records(path, text)
    if not (open_quote or text.endswith("\n")) and records:
        records.pop()   # a cut-short last record from a killed run
    if not records:
        raise RecorderError(f"{path}: the header row is cut short, expected a header row")
    header = records[0][1]
    missing = [c for c in required if c not in header]
    if missing:
        raise RecorderError(f"{path}: not a run record: missing column(s) {', '.join(missing)}")
    rows = []
    for line_no, values in records[1:]:
        if len(values) != len(header):
            raise RecorderError(f"{path}: line {line_no}: {len(values)} values, "
                                f"expected {len(header)}")
        rows.append(dict(zip(header, values, strict=True)))
    return header, rows


def _csv_records(path: Path, text: str) -> tuple[list[tuple[int, list[str]]], bool]:
    """(first line number, values) of every record, and whether the file ends inside a
    quoted value (a cut-short last record, which is not in the list)."""
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    records = []
    line_no = 1
    try:
        for values in reader:
            records.append((line_no, values))
            line_no = reader.line_num + 1
    except csv.Error as exc:
        if str(exc) == "unexpected end of data":      # strict: only at the end, in quotes
            return records, True
        raise RecorderError(f"{path}: line {line_no}: not a CSV record: {exc}") from None
    return records, False


# --------------------------------------------------------------------------- writer process
def _format(value) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


class _CsvLines:
    """Rows to CSV text with the csv module: minimal quoting, "\\n" line ends, floats as repr.

    The csv module quotes a value holding a comma, a quote or a "\\n", but not a lone
    "\\r" when the line end is "\\n"; a row with such a value is written with every value
    quoted, so that no reader takes the "\\r" for the end of the row."""

    def __init__(self):
        self._buffer = io.StringIO(newline="")
        self._minimal = csv.writer(self._buffer, lineterminator="\n")
        self._quoted = csv.writer(self._buffer, lineterminator="\n", quoting=csv.QUOTE_ALL)

    def add(self, row) -> None:
        cells = [_format(v) for v in row]
        if any("\r" in c for c in cells):
            self._quoted.writerow(cells)
        else:
            self._minimal.writerow(cells)

    def take(self) -> str:
        """The text of the rows added since the last call."""
        text = self._buffer.getvalue()
        self._buffer.seek(0)
        self._buffer.truncate()
        return text


def _writer_main(spec_json: str, read_fd: int) -> int:
    spec = json.loads(spec_json)
    run_dir = Path(spec["run_dir"])
    files = []
    written = []
    status = sys.stdout

    def report(line: str) -> None:
        try:
            status.write(line + "\n")
            status.flush()
        except OSError:
            pass    # the loop is gone (killed): the files are what counts

    def fail(message: str) -> None:
        report(f"error {message}")

    lines = _CsvLines()
    try:
        for filename, columns in spec["streams"]:
            f = open(run_dir / filename, "x", encoding="utf-8", newline="")
            lines.add(columns)
            f.write(lines.take())
            f.flush()
            files.append(f)
            written.append(0)
    except OSError as exc:
        fail(f"cannot create {exc.filename}: {exc.strerror}")
        return 1

    os.set_blocking(read_fd, False)
    buffer = bytearray()
    ok = True
    while True:
        try:
            chunk = os.read(read_fd, 1 << 16)
        except BlockingIOError:
            # Poll instead of blocking: a reader asleep on the pipe makes every loop
            # write pay for waking it (a cross-CPU wake-up, ~15 us in a VM).
            time.sleep(_POLL_S)
            continue
        if chunk:
            buffer += chunk
        rows_by_file: dict[int, list[tuple]] = {}
        offset = 0
        while len(buffer) - offset >= _LENGTH.size:
            (n,) = _LENGTH.unpack_from(buffer, offset)
            if n > _MAX_FRAME:
                fail(f"corrupt recorder frame of {n} bytes")
                return 1
            if len(buffer) - offset - _LENGTH.size < n:
                break
            stream, row = pickle.loads(bytes(buffer[offset + _LENGTH.size: offset + _LENGTH.size + n]))
            offset += _LENGTH.size + n
            rows_by_file.setdefault(stream, []).append(row)
        del buffer[:offset]
        if ok:
            try:
                for stream, rows in rows_by_file.items():
                    for row in rows:
                        lines.add(row)
                    files[stream].write(lines.take())
                    files[stream].flush()
                    written[stream] += len(rows)
            except OSError as exc:
                ok = False
                what = "disk full" if exc.errno == errno.ENOSPC else exc.strerror
                fail(f"writing {files[stream].name}: {what}")
        if not chunk:
            break
    for f in files:
        try:
            f.close()
        except OSError:
            pass
    report("written " + json.dumps(written))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(_writer_main(sys.argv[1], int(sys.argv[2])))
