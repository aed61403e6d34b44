"""The bag writer: a rosbag2 v9 MCAP bag as ``ros2 bag record`` on Jazzy writes it, with rosbags.

:class:`BagSink` refuses an existing path, registers topics with their message definition, RIHS01
type hash and the publishers' offered QoS, writes CDR bytes unchanged and counts what it wrote
per topic. The metadata say what rosbag2 on Jazzy says: ``ros_distro: jazzy`` in
``metadata.yaml`` and in the MCAP ``rosbag2`` metadata record (``serialized_metadata`` and
``ROS_DISTRO``), ``type_description_hash`` per topic and ``topic_type_hash`` beside
``offered_qos_profiles`` in each MCAP channel's metadata. Types missing from rosbags' Jazzy
typestore are taught from the installed ``.msg`` files. No rclpy: QoS profiles are read by
attribute.
"""

from __future__ import annotations

import os
import re
import sys
import threading
from io import BytesIO
from pathlib import Path

from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.rosbag2 import storage_mcap
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

ROS_DISTRO = "jazzy"
TYPESTORE = Stores.ROS2_JAZZY


class RecorderError(RuntimeError):
    """A condition that stops the recorder with exit code 2 (the message is the one line)."""


# --- QoS ---------------------------------------------------------------------------------------

def _qos_time(duration) -> QosTime:
    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    return QosTime(sec, nsec)


def to_bag_qos(profile) -> Qos:
    """A QoS profile (rclpy's ``QoSProfile`` or anything with its attributes) as the rosbags
    ``Qos`` written to ``offered_qos_profiles``."""
    def enum(kind, policy):
        return kind[policy.name] if policy.name in kind.__members__ else kind.UNKNOWN

    return Qos(history=enum(QosHistory, profile.history), depth=int(profile.depth),
               reliability=enum(QosReliability, profile.reliability),
               durability=enum(QosDurability, profile.durability),
               deadline=_qos_time(profile.deadline), lifespan=_qos_time(profile.lifespan),
               liveliness=enum(QosLiveliness, profile.liveliness),
               liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


# --- rosbags, with the metadata of rosbag2 on Jazzy ----------------------------------------------

_DISTRO_LINE = re.compile(r"^(\s*)ros_distro: rosbags$", re.MULTILINE)


def _with_distro(serialized: str) -> str:
    """The bag information YAML (``rosbag2_bagfile_information`` or its content) with
    ``ros_distro`` set to :data:`ROS_DISTRO`: rosbags' one ``ros_distro: rosbags`` line
    rewritten in place (parsing and dumping the YAML again cost most of a bag's close), else
    through the YAML."""
    new, n = _DISTRO_LINE.subn(rf"\1ros_distro: {ROS_DISTRO}", serialized)
    if n == 1:
        return new
    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    yaml.width = 4096   # a hash on one line, as rosbag2 writes it
    doc = yaml.load(serialized)
    info = doc.get("rosbag2_bagfile_information", doc)
    info["ros_distro"] = ROS_DISTRO
    out = BytesIO()
    yaml.dump(doc, out)
    return out.getvalue().decode()


class _JazzyMcap(storage_mcap.McapWriter):
    """rosbags' MCAP storage with the channel and ``rosbag2`` metadata of rosbag2 on Jazzy."""

    def add_connection(self, connection, offered_qos_profiles: str) -> None:
        meta = BytesIO()
        for key, value in (("offered_qos_profiles", offered_qos_profiles),
                           ("topic_type_hash", connection.digest)):
            storage_mcap.write_string(meta, key)
            storage_mcap.write_string(meta, value)
        self.channels.append(storage_mcap.Channel(
            connection.id, connection.msgtype, connection.topic,
            connection.ext.serialization_format, meta.getvalue()))
        self.channel_stats[connection.id] = 0
        storage_mcap.write_channel(self.chunk.bio, self.channels[-1], self.schemas)

    def close(self, version: int, metadata: str) -> None:
        # rosbag2 (Jazzy) reads the distribution from the key ROS_DISTRO of the metadata record
        # named rosbag2; rosbags writes that record with the YAML only: add the key to it
        metadata = _with_distro(metadata).strip()
        write_record = storage_mcap.write_record

        def record(bio, op, rec):
            if op == 0x0C:   # the one metadata record rosbags writes
                rec = BytesIO()
                storage_mcap.write_string(rec, "rosbag2")
                sub = BytesIO()
                for key, value in (("serialized_metadata", metadata),
                                   ("ROS_DISTRO", ROS_DISTRO)):
                    storage_mcap.write_string(sub, key)
                    storage_mcap.write_string(sub, value)
                storage_mcap.write_uint32(rec, sub.tell())
                rec.write(sub.getbuffer())
            write_record(bio, op, rec)

        storage_mcap.write_record = record
        try:
            super().close(version, metadata)
        finally:
            storage_mcap.write_record = write_record


class _JazzyWriter(Writer):
    """rosbags' writer with :class:`_JazzyMcap` and ``ros_distro: jazzy`` in metadata.yaml."""

    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: _JazzyMcap}

    def close(self) -> None:
        super().close()
        text = self.metapath.read_text("utf8")
        tmp = self.metapath.with_suffix(".yaml.tmp")
        tmp.write_text(_with_distro(text), "utf8")
        tmp.replace(self.metapath)


# --- the sink ----------------------------------------------------------------------------------

def _share_msg_file(msgtype: str) -> str | None:
    """The installed ``share/<pkg>/<kind>/<Name>.msg`` of ``pkg/kind/Name``, if any: under a
    prefix of ``AMENT_PREFIX_PATH`` (a ROS install) or this Python's prefix (the wheels)."""
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts):
        return None
    pkg, kind, name = parts
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for prefix in prefixes + [sys.prefix]:
        path = os.path.join(prefix, "share", pkg, kind, f"{name}.msg")
        if os.path.isfile(path):
            return path
    return None


class BagSink:
    """A rosbag2 v9 MCAP writer that a recording thread and the node's thread may share."""

    def __init__(self, path: str, recorder: str = "piezo_control.nodes.recorder"):
        self.path = os.path.abspath(path)
        if os.path.lexists(self.path):
            raise RecorderError(f"output {path!r} exists already: refusing to overwrite it "
                                "(choose another output or remove it)")
        self.typestore = get_typestore(TYPESTORE)
        try:
            os.makedirs(os.path.dirname(self.path), exist_ok=True)
            self._writer = _JazzyWriter(Path(self.path), version=9,
                                        storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except (WriterError, OSError) as exc:
            raise RecorderError(f"cannot create the bag {path!r}: {exc}") from None
        self._writer.set_custom_data("recorder", recorder)
        self.counts: dict = {}         # topic -> messages written
        self._lock = threading.Lock()  # add_topic (node thread) vs write (recording thread)
        self._closed = False

    def knows(self, msgtype: str) -> bool:
        """Whether the type's definition can go in the bag: in the Jazzy typestore, or taught
        to it from the installed ``.msg`` file (nested unknown types: not recordable)."""
        if msgtype in self.typestore.fielddefs:
            return True
        path = _share_msg_file(msgtype)
        if path is None:
            return False
        try:
            with open(path, encoding="utf-8") as fh:
                self.typestore.register(get_types_from_msg(fh.read(), msgtype))
            self.typestore.generate_msgdef(msgtype, ros_version=2)
        except Exception:
            return False
        return msgtype in self.typestore.fielddefs

    def type_hash(self, msgtype: str) -> str:
        """The RIHS01 hash of a known type (what the bag records for it)."""
        return self.typestore.hash_rihs01(msgtype)

    def add_topic(self, topic: str, msgtype: str, offered_qos=()):
        """Register a topic; returns its connection (what ``write`` takes)."""
        with self._lock:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore,
                                               offered_qos_profiles=list(offered_qos))
            self.counts[topic] = 0
        return conn

    def write(self, items) -> None:
        """Write ``(connection, stamp_ns, cdr_bytes)`` items, in order."""
        with self._lock:
            write, counts = self._writer.write, self.counts
            for conn, stamp, data in items:
                write(conn, stamp, data)
                counts[conn.topic] += 1

    def close(self) -> None:
        """The MCAP summary and ``metadata.yaml``: the bag is complete. Idempotent."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._writer.close()

    @property
    def total(self) -> int:
        return sum(self.counts.values())
