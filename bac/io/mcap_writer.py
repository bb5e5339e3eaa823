"""The MCAP writer of bac's logs: finished, chunked (zstd), indexed segments, JSON messages
with JSON Schemas (``bac.io.mcap_log`` builds the messages and re-exports these)."""

from __future__ import annotations

import json
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer


class SegmentedMcapWriter:
    """Writes ``<dir>/<prefix>-<NNN>.mcap`` files, each a complete, finished MCAP.

    ``rotate()`` finishes the current segment and starts the next; ``close()`` finishes the last.
    ``on_new_segment(writer)`` is called after each segment opens (to re-send static topics).
    Log times are forced monotonic per channel (a later time never precedes an earlier one).
    """

    def __init__(self, directory, prefix: str, schemas: dict[str, dict],
                 topics: dict[str, str], first_index: int = 0, on_new_segment=None):
        self.dir = Path(directory)
        self.prefix = prefix
        self.schemas = schemas
        self.topics = topics
        self.index = first_index
        self.on_new_segment = on_new_segment
        self._file = self._writer = None
        self._channels: dict[str, int] = {}
        self._last_ns: dict[str, int] = {}
        self.paths: list[Path] = []

    @property
    def path(self) -> Path:
        return self.dir / f"{self.prefix}-{self.index:03d}.mcap"

    def _open(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        w = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        w.start(profile="", library="bac")
        schema_ids = {}
        for topic, sname in self.topics.items():
            if sname not in schema_ids:
                schema_ids[sname] = w.register_schema(
                    name=sname, encoding="jsonschema",
                    data=json.dumps(self.schemas[sname]).encode())
            self._channels[topic] = w.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_ids[sname])
        self._writer = w
        self.paths.append(self.path)
        if self.on_new_segment is not None:
            self.on_new_segment(self)

    def write(self, topic: str, msg: dict, log_time_ns: int) -> None:
        if self._writer is None:
            self._open()
        t = max(int(log_time_ns), self._last_ns.get(topic, 0))
        self._last_ns[topic] = t
        data = json.dumps(msg, allow_nan=False, separators=(",", ":")).encode()
        self._writer.add_message(channel_id=self._channels[topic], log_time=t, publish_time=t,
                                 data=data)

    def rotate(self) -> None:
        if self._writer is not None:
            self.close()
            self.index += 1

    def close(self) -> None:
        """Finish the current segment (idempotent)."""
        w, f = self._writer, self._file
        self._writer = self._file = None
        if w is not None:
            try:
                w.finish()
            finally:
                f.close()


def is_finished(path: str | Path) -> bool:
    """True when the MCAP at ``path`` has a readable summary (a finished segment)."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:  # noqa: BLE001 - any parse failure means unfinished
        return False


def next_segment_index(directory, prefix: str) -> int:
    """Index after the highest existing segment; unfinished ones are renamed ``*.incomplete``."""
    d = Path(directory)
    best = -1
    for p in sorted(d.glob(f"{prefix}-*.mcap")):
        try:
            idx = int(p.stem.rsplit("-", 1)[1])
        except ValueError:
            continue
        if not is_finished(p):
            p.rename(p.with_name(p.name + ".incomplete"))
        best = max(best, idx)
    return best + 1
