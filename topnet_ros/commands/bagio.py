"""rosbag2 input and output for the commands: one reader, one writer, shared by ``topnet
replay``, ``topnet kitti2bag``, ``topnet eval --bag`` and ``topnet render BAG``.

With msg_adapters/typestore.py, the commands are the only code that imports rosbags.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from rosbags.interfaces import (
    Connection,
    MessageDefinitionFormat,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

from msg_adapters.typestore import jazzy_typestore
from topnet_ros.errors import ConfigError, DataError

STORAGES: dict[str, StoragePlugin] = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
# What a stored message's bytes may start with: the CDR encapsulation header (little or
# big endian plain CDR).
CDR_HEADERS = (b'\x00\x01\x00\x00', b'\x00\x00\x00\x00')

# rmw's "infinite" duration, which ros2 bag records for deadline, lifespan and lease.
_INFINITE = QosTime(sec=9223372036, nsec=854775807)


def qos_profile(depth: int, *, transient_local: bool = False) -> Qos:
    """The offered QoS of a reliable publisher (transient_local for latched topics)."""
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=depth,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        deadline=_INFINITE,
        lifespan=_INFINITE,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_INFINITE,
        avoid_ros_namespace_conventions=False,
    )


# ---------------------------------------------------------------------------------------------
# Bag input and output


def prepare_output(path: str | Path, force: bool) -> Path:
    """Check that ``path`` may be written as a new bag, removing an old bag with ``force``.

    Only a folder that looks like a rosbag2 bag (metadata.yaml, .mcap or .db3 files and
    nothing else) is removed, so a mistyped path never deletes unrelated data.

    Raises:
        DataError: ``path`` exists and ``force`` is False, or it is not a bag.
    """
    path = Path(path)
    if not path.exists():
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise DataError(f'{path}: cannot create its parent folder: {err}') from None
        return path
    if not force:
        raise DataError(f'{path} exists; pass --force to overwrite it')
    entries = list(path.iterdir()) if path.is_dir() else None
    bag_like = entries is not None and all(
        e.is_file() and (e.name == 'metadata.yaml' or e.suffix in ('.mcap', '.db3', '.zstd'))
        for e in entries
    )
    if not bag_like:
        raise DataError(f'{path} exists and is not a rosbag2 bag folder; not removing it')
    shutil.rmtree(path)
    return path


class BagWriter:
    """A rosbag2 writer (format version 9) whose topics are added on first write.

    Args:
        path: the bag folder to create (must not exist; see :func:`prepare_output`).
        storage: 'mcap' (default) or 'sqlite3'.
        typestore: the rosbags typestore messages are serialised with (Jazzy by default).
    """

    def __init__(self, path: str | Path, storage: str = 'mcap', typestore: Any = None) -> None:
        if storage not in STORAGES:
            raise ConfigError(f'storage must be one of {list(STORAGES)}, got {storage!r}')
        self.path = Path(path)
        self.typestore = typestore if typestore is not None else jazzy_typestore()
        self._writer = Writer(self.path, version=9, storage_plugin=STORAGES[storage])
        self._writer.open()
        self._connections: dict[tuple[str, str], Connection] = {}
        self.counts: dict[str, int] = {}

    def _connection(
        self, topic: str, msgtype: str, qos: Qos, msgdef: str | None, digest: str | None
    ) -> Connection:
        key = (topic, msgtype)
        conn = self._connections.get(key)
        if conn is None:
            if msgdef is not None and digest:
                conn = self._writer.add_connection(
                    topic, msgtype, msgdef=msgdef, rihs01=digest, offered_qos_profiles=[qos]
                )
            else:
                conn = self._writer.add_connection(
                    topic, msgtype, typestore=self.typestore, offered_qos_profiles=[qos]
                )
            self._connections[key] = conn
        return conn

    def write(
        self, topic: str, msgtype: str, log_time_ns: int, msg: Any, qos: Qos | None = None
    ) -> None:
        """Serialise ``msg`` (a message of this writer's typestore) onto ``topic``."""
        conn = self._connection(topic, msgtype, qos or qos_profile(10), None, None)
        self._writer.write(conn, int(log_time_ns), self.typestore.serialize_cdr(msg, msgtype))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def write_raw(
        self,
        topic: str,
        msgtype: str,
        log_time_ns: int,
        data: bytes | memoryview,
        *,
        msgdef: str | None,
        digest: str | None,
        qos: Qos,
    ) -> None:
        """Copy already serialised CDR bytes, with the definition they were written with."""
        conn = self._connection(topic, msgtype, qos, msgdef, digest)
        self._writer.write(conn, int(log_time_ns), data)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> None:
        """Finish the bag (index, summary and metadata.yaml): it is then complete and valid."""
        if self._writer.storage is not None:
            self._writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class BagReader:
    """A rosbag2 bag (folder with metadata.yaml, or a lone .mcap/.db3 file), opened.

    Messages decode with the definitions the bag carries, as rosbags' AnyReader does; types
    a bag stores without a definition (rosbag2 before format 8) fall back to Jazzy's. Unlike
    AnyReader this takes a folder named ``*.bag`` as rosbag2 (AnyReader reads any ``.bag``
    as ROS 1).

    Raises:
        DataError: the path is missing or not a readable rosbag2 bag.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DataError(f'{self.path}: bag not found')
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as err:  # rosbags raises several error types for unreadable bags
            raise DataError(f'{self.path}: cannot open as a rosbag2 bag: {err}') from None
        self.connections: list[Connection] = list(self._reader.connections)
        try:
            self.typestore = _bag_typestore(self.connections)
        except Exception as err:
            self._reader.close()
            raise DataError(f'{self.path}: bad message definitions: {err}') from None

    def messages(
        self, connections: Iterable[Connection] = ()
    ) -> Iterator[tuple[Connection, int, Any]]:
        """(connection, log time ns, raw CDR bytes) in log-time order."""
        return self._reader.messages(connections=list(connections))

    def deserialize(self, raw: bytes | memoryview, msgtype: str) -> Any:
        """Decode CDR bytes with the bag's definition of ``msgtype``."""
        return self.typestore.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        """Close the bag."""
        if self._reader.is_open:
            self._reader.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _bag_typestore(connections: Iterable[Connection]) -> Any:
    """A typestore of the definitions stored with ``connections`` (Jazzy's where none)."""
    jazzy = jazzy_typestore()
    types: dict[str, Any] = {}
    for conn in connections:
        fmt, text = conn.msgdef.format, conn.msgdef.data
        if fmt == MessageDefinitionFormat.MSG:
            types.update(get_types_from_msg(text, conn.msgtype))
        elif fmt == MessageDefinitionFormat.IDL:
            # Several IDL files concatenated, each after a '=' * 80 line and an 'IDL: ' line.
            sep = '=' * 80 + '\n'
            if text.startswith(sep + 'IDL: '):
                parts = [part.split('\n', 1)[1] for part in text.split(sep)[1:]]
            else:
                parts = [text]
            for part in parts:
                types.update(get_types_from_idl(part))
        elif conn.msgtype in jazzy.fielddefs:
            types[conn.msgtype] = jazzy.fielddefs[conn.msgtype]
        else:
            raise DataError(f'topic {conn.topic}: {conn.msgtype} has no stored definition and is '
                            'not a ROS 2 Jazzy type')  # fmt: skip
    typestore = get_typestore(Stores.EMPTY)
    typestore.register(types)
    return typestore


def open_reader(path: str | Path) -> BagReader:
    """An opened :class:`BagReader` of the rosbag2 bag ``path`` (mcap or sqlite3)."""
    return BagReader(path)


def read_messages(path: str | Path, topics: Iterable[str]) -> Iterator[tuple[str, int, Any]]:
    """Decoded messages of ``topics`` in log-time order: (topic, log time ns, message).

    Topics the bag lacks are skipped. Messages are rosbags dataclasses of the bag's own
    definitions.

    Raises:
        DataError: the bag cannot be opened, or a message cannot be decoded (naming its topic
            and log time).
    """
    wanted = set(topics)
    reader = open_reader(path)
    try:
        conns = [c for c in reader.connections if c.topic in wanted]
        if not conns:
            return
        for conn, log_ns, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as err:
                raise DataError(
                    f'{path}: message on {conn.topic} at {log_ns} ns cannot be decoded: {err}'
                ) from None
            yield conn.topic, log_ns, msg
    finally:
        reader.close()


def connection_qos(conn: Connection) -> Qos:
    profiles = getattr(conn.ext, 'offered_qos_profiles', None) or []
    return profiles[0] if profiles else qos_profile(10)


def connection_msgdef(conn: Connection) -> tuple[str | None, str | None]:
    """The definition text and hash to copy a connection with (None: use the typestore)."""
    if conn.msgdef.format == MessageDefinitionFormat.NONE or not conn.digest:
        return None, None
    return conn.msgdef.data, conn.digest
