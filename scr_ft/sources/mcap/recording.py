"""One open .mcap file, read through its index, or by a streaming pass when the file is truncated."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from ... import fs
from ...errors import ClipError
from .schemas import IMAGE_SCHEMAS, schema_key


class Recording:
    """One open .mcap file: the indexed (seeking) reader, or a streaming pass if it is truncated."""

    def __init__(self, path: str, allow_truncated: bool):
        from mcap.exceptions import McapError
        from mcap.reader import SeekingReader

        self.path = path
        self.truncated = ""  # why the streaming fallback was used ("" when the file is whole)
        self.summary = None
        try:
            # remote: a ranged file object, so the seeking reader fetches the summary and the chunks it needs
            self._file = fs.open_input(path)
        except OSError as e:
            raise ClipError("missing_media", f"{path}: {e.strerror}") from e
        try:
            self.reader = SeekingReader(self._file, validate_crcs=True)  # a damaged chunk fails, not decodes
        except (McapError, EOFError, ValueError) as e:  # bad magic, empty file
            self.close()
            raise ClipError("unreadable_mcap", f"{path}: not an MCAP file ({type(e).__name__}: {e})") from e
        try:
            self.summary = self.reader.get_summary()
        except (McapError, EOFError, ValueError, OSError) as e:  # no footer: the recorder stopped mid-file
            if not allow_truncated:
                self.close()
                raise ClipError("truncated_mcap", f"{path}: no readable footer/summary ({type(e).__name__}: {e}); "
                                                  "set allow_truncated: true to use the readable part") from e
            self.truncated = f"{type(e).__name__}: {e}"

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Recording:  # noqa: PYI034
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def records(self, topics: set[str] | None, start: int | None = None, stop: int | None = None,
                metadata_only: bool = False) -> Iterator[tuple[Any, Any, Any]]:
        """(schema, channel, message) in file order, log time in [start, stop); or (None, None, Metadata)."""
        try:
            if self.truncated:
                yield from self._stream(topics, start, stop, metadata_only)
            elif metadata_only:
                yield from ((None, None, m) for m in self.reader.iter_metadata())
            else:
                yield from self.reader.iter_messages(topics=sorted(topics) if topics is not None else None,
                                                     log_time_order=False, starting_at=start, ending_before=stop)
        except Exception as e:  # McapError, EndOfFile, and zstd/lz4 errors of a damaged chunk (own types)
            if self.truncated:
                return  # the readable part ends here
            raise ClipError("corrupt_mcap", f"{self.path}: {type(e).__name__}: {e}") from e

    def _stream(self, topics, start, stop, metadata_only):
        from mcap.records import Channel, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader

        self._file.seek(0)
        schemas, channels = {}, {}
        for rec in StreamReader(self._file, validate_crcs=True).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Metadata) and metadata_only:
                yield None, None, rec
            elif isinstance(rec, Message) and not metadata_only:
                channel = channels.get(rec.channel_id)
                if channel is None or (topics is not None and channel.topic not in topics):
                    continue
                if (start is not None and rec.log_time < start) or (stop is not None and rec.log_time >= stop):
                    continue
                yield schemas.get(channel.schema_id), channel, rec

    def image_topics(self) -> dict[str, tuple[str, str, str]]:
        """Topic -> schema key of the channels whose schema is an image type (from the summary)."""
        if self.summary is None:
            return {}
        out = {}
        for channel in self.summary.channels.values():
            key = schema_key(self.summary.schemas.get(channel.schema_id), channel)
            if key in IMAGE_SCHEMAS:
                out[channel.topic] = key
        return out

    def span(self) -> tuple[int, int] | None:
        """[first, last] message log time of the recording, from its statistics when it has them."""
        stats = self.summary.statistics if self.summary is not None else None
        if stats is not None and stats.message_count:
            return stats.message_start_time, stats.message_end_time
        times = [m.log_time for _, _, m in self.records(None)]
        return (min(times), max(times)) if times else None


