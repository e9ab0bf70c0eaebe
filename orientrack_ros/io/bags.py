"""Reading and writing bags with the ``rosbags`` library (no rosbag2, no rclpy).

:class:`BagSource` opens a rosbag2 folder, a single ``.mcap`` or ``.db3`` file, or a
ROS 1 ``.bag`` and yields every selected message as ROS 2 CDR bytes in receive-time
order, ready to publish. :class:`BagWriter` writes a rosbag2 bag under a temporary name
and renames it only when everything was written, so a failed import leaves nothing.
"""

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import OrientrackError

#: storages we write; the Jazzy default is mcap
STORAGES = ('mcap', 'sqlite3')


class BagError(OrientrackError):
    """A bag that cannot be read or written; the message says why in one line."""


def jazzy_typestore():
    """Return the ROS 2 Jazzy type store (not ``LATEST``: that is a newer distro)."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


@dataclass
class TopicInfo:
    """One topic of a bag."""

    name: str
    msgtype: str               #: ``pkg/msg/Name``
    count: int
    qos: list = field(default_factory=list)   #: recorded rosbags ``Qos`` profiles (rosbag2)
    latching: bool = False     #: ROS 1 latched topic


def bag_kind(path):
    """'rosbag2' or 'ros1' for a path, or raise :class:`BagError` saying what is wrong."""
    p = Path(path)
    if not str(path):
        raise BagError('no bag given (parameter bag is empty)')
    if not p.exists():
        raise BagError(f'no such bag: {str(path)!r}')
    if p.is_dir():
        if (p / 'metadata.yaml').is_file():
            return 'rosbag2'
        inner = sorted(x.name for x in p.iterdir())
        if not inner:
            raise BagError(f'{str(path)!r} is an empty folder, not a bag')
        raise BagError(f'{str(path)!r} is a folder without metadata.yaml, not a rosbag2 bag '
                       f'(it holds {inner[:5]!r})')
    suffix = p.suffix.lower()
    if suffix == '.bag':
        return 'ros1'
    if suffix in ('.mcap', '.db3'):
        return 'rosbag2'
    raise BagError(f'unknown storage of {str(path)!r}: expected a rosbag2 folder, '
                   f'a .mcap or .db3 file, or a ROS 1 .bag')


def message_class(msgtype):
    """Import the rclpy message class of ``pkg/msg/Name``; None if not installed."""
    import importlib
    parts = msgtype.split('/')
    if len(parts) != 3:
        return None
    try:
        return getattr(importlib.import_module(f'{parts[0]}.{parts[1]}'), parts[2])
    except (ImportError, AttributeError):
        return None


class BagSource:
    """A bag opened for replay: topics, time range and a CDR message stream.

    :param path: rosbag2 folder, ``.mcap``/``.db3`` file or ROS 1 ``.bag``.
    :raises BagError: missing, unreadable, corrupt or unknown bag.
    """

    def __init__(self, path):
        from rosbags.highlevel import AnyReader
        self.path = str(path)
        self.kind = bag_kind(path)
        self.target = jazzy_typestore()
        try:
            self.reader = AnyReader([Path(path)], default_typestore=self.target)
            self.reader.open()
        except Exception as e:  # rosbags raises many types for corrupt files
            raise BagError(f'cannot read bag {self.path!r}: {_one_line(e)}') from None
        self.topics = {}
        for c in self.reader.connections:
            info = self.topics.get(c.topic)
            ext = c.ext
            if info is None:
                info = self.topics[c.topic] = TopicInfo(c.topic, c.msgtype, 0)
            info.count += c.msgcount
            if hasattr(ext, 'offered_qos_profiles'):
                info.qos.extend(ext.offered_qos_profiles or [])
            if getattr(ext, 'latching', 0):
                info.latching = True
        if not self.topics:
            raise BagError(f'bag {self.path!r} holds no topics')
        self.start_ns = int(self.reader.start_time)
        self.end_ns = int(self.reader.end_time)

    @property
    def duration(self):
        """Recorded span in s."""
        return (self.end_ns - self.start_ns) * 1e-9

    def select(self, topics=(), exclude=()):
        """Names of the topics to replay.

        :raises BagError: a requested topic is not in the bag.
        """
        missing = [t for t in topics if t not in self.topics]
        if missing:
            raise BagError(f'topic(s) {missing!r} not in {self.path!r}; it has '
                           f'{sorted(self.topics)!r}')
        names = list(topics) if topics else sorted(self.topics)
        return [n for n in names if n not in set(exclude)]

    def messages(self, topics, start_ns=None, stop_ns=None):
        """Yield ``(topic, msgtype, t_ns, cdr_or_None, error)`` in receive-time order.

        ``cdr`` is ROS 2 CDR for the Jazzy definition of the type; when a message
        cannot be converted, it is None and ``error`` says why (the caller counts it).
        """
        conns = [c for c in self.reader.connections if c.topic in set(topics)]
        for conn, t, raw in self._guarded(self.reader.messages(connections=conns,
                                                               start=start_ns, stop=stop_ns)):
            try:
                data = self.to_cdr(raw, conn.msgtype)
            except Exception as e:  # a corrupt or foreign message: counted by the caller
                yield conn.topic, conn.msgtype, t, None, _one_line(e)
                continue
            yield conn.topic, conn.msgtype, t, data, ''

    def _guarded(self, it):
        """Iterate, turning a storage failure half-way (truncated file) into BagError."""
        try:
            yield from it
        except Exception as e:
            raise BagError(f'cannot read bag {self.path!r} (damaged after the start?): '
                           f'{_one_line(e)}') from None

    def to_cdr(self, raw, msgtype):
        """Jazzy CDR bytes of one recorded message (checked by deserialising it)."""
        if self.kind == 'ros1':
            # through the bag's own definition, then serialised as the Jazzy type:
            # ROS 1 Header.seq is dropped, any other difference raises
            msg = self.reader.typestore.deserialize_ros1(raw, msgtype)
            return bytes(self.target.serialize_cdr(msg, msgtype))
        self.target.deserialize_cdr(raw, msgtype)
        return bytes(raw)

    def read_topic(self, topic, progress=None):
        """All messages of one topic as ``[(t_ns, rosbags message)]`` (offline tools).

        :param progress: optional ``progress(iterable, desc=..., total=...)`` wrapper
            (a tqdm-like progress bar).
        """
        if topic not in self.topics:
            raise BagError(f'topic {topic!r} not in {self.path!r}; it has '
                           f'{sorted(self.topics)!r}')
        conns = [c for c in self.reader.connections if c.topic == topic]
        out = []
        it = self._guarded(self.reader.messages(connections=conns))
        if progress is not None:
            it = progress(it, desc=f'reading {topic}', total=self.topics[topic].count)
        for conn, t, raw in it:
            try:
                out.append((t, self.reader.deserialize(raw, conn.msgtype)))
            except Exception as e:
                raise BagError(f'cannot deserialize a {conn.msgtype} on {topic}: '
                               f'{_one_line(e)}') from None
        return out

    def close(self):
        """Close the files."""
        try:
            self.reader.close()
        except Exception:  # already closed
            pass

    def __enter__(self):
        """Context manager."""
        return self

    def __exit__(self, *exc):
        """Close on exit."""
        self.close()


def _one_line(e):
    text = str(e) or type(e).__name__
    return ' '.join(text.split())


def qos_profile(reliable=True, depth=10, transient_local=False):
    """Build a rosbags ``Qos`` to record with a topic (as ``ros2 bag record`` does)."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=depth,
               reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               durability=(QosDurability.TRANSIENT_LOCAL if transient_local
                           else QosDurability.VOLATILE),
               deadline=zero, lifespan=zero, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=zero, avoid_ros_namespace_conventions=False)


class BagWriter:
    """Write a rosbag2 bag atomically: into ``<path>.partial``, renamed on success.

    Use as a context manager; an exception inside removes the partial bag.

    :param path: the bag folder to create (must not exist unless ``overwrite``).
    :param storage: 'mcap' (default, as Jazzy) or 'sqlite3'.
    """

    def __init__(self, path, storage='mcap', overwrite=False):
        from rosbags.rosbag2 import StoragePlugin, Writer
        if storage not in STORAGES:
            raise BagError(f'storage must be one of {STORAGES!r}, got {storage!r}')
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise BagError(f'{str(path)!r} exists already; choose another output or pass '
                           f'--overwrite')
        self.partial = self.path.with_name(self.path.name + '.partial')
        if self.partial.exists():
            shutil.rmtree(self.partial)
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        self.typestore = jazzy_typestore()
        self.types = self.typestore.types
        self._writer = Writer(self.partial, version=9, storage_plugin=plugin)
        self._conns = {}
        self._overwrite = overwrite
        self.counts = {}

    def __enter__(self):
        """Open the partial bag."""
        self._writer.open()
        return self

    def add_topic(self, topic, msgtype, qos=None):
        """Declare a topic (with the QoS to record, reliable depth 10 by default)."""
        self._conns[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self.typestore,
            offered_qos_profiles=[qos or qos_profile()])
        self.counts[topic] = 0

    def write(self, topic, t_ns, msg):
        """Serialise a rosbags message and write it at receive time ``t_ns``."""
        conn = self._conns[topic]
        self._writer.write(conn, int(t_ns), self.typestore.serialize_cdr(msg, conn.msgtype))
        self.counts[topic] += 1

    def write_raw(self, topic, t_ns, data):
        """Write already serialised CDR bytes."""
        self._writer.write(self._conns[topic], int(t_ns), data)
        self.counts[topic] += 1

    def __exit__(self, exc_type, exc, tb):
        """Close; rename on success, remove the partial bag on failure."""
        if exc_type is not None:
            try:
                self._writer.close()
            except Exception:
                pass
            shutil.rmtree(self.partial, ignore_errors=True)
            return False
        self._writer.close()
        # the storage file is named after the folder: rename it with the folder
        for f in self.partial.iterdir():
            if f.name.startswith(self.partial.name):
                new = f.with_name(self.path.name + f.name[len(self.partial.name):])
                f.rename(new)
        meta = self.partial / 'metadata.yaml'
        meta.write_text(meta.read_text().replace(self.partial.name, self.path.name))
        if self.path.exists() and self._overwrite:
            shutil.rmtree(self.path)
        os.replace(self.partial, self.path)
        return False


# message builders for the importers (rosbags message classes have no defaults) --------
def _time(types, t):
    sec = int(np.floor(t))
    nsec = min(int(round((t - sec) * 1e9)), 999_999_999)
    return types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)


def header(types, t, frame_id):
    """std_msgs/Header at stamp t (s)."""
    return types['std_msgs/msg/Header'](stamp=_time(types, t), frame_id=frame_id)


def imu_message(types, t, frame_id, gyro, accel, gyro_var=0.0, accel_var=0.0):
    """sensor_msgs/Imu without orientation (covariance[0] = -1, REP-145)."""
    v3 = types['geometry_msgs/msg/Vector3']
    q = types['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)
    no = np.zeros(9)
    no[0] = -1.0
    return types['sensor_msgs/msg/Imu'](
        header=header(types, t, frame_id), orientation=q, orientation_covariance=no,
        angular_velocity=v3(x=float(gyro[0]), y=float(gyro[1]), z=float(gyro[2])),
        angular_velocity_covariance=np.eye(3).ravel() * gyro_var,
        linear_acceleration=v3(x=float(accel[0]), y=float(accel[1]), z=float(accel[2])),
        linear_acceleration_covariance=np.eye(3).ravel() * accel_var)


def quaternion_stamped(types, t, frame_id, q):
    """geometry_msgs/QuaternionStamped from (x, y, z, w)."""
    return types['geometry_msgs/msg/QuaternionStamped'](
        header=header(types, t, frame_id),
        quaternion=types['geometry_msgs/msg/Quaternion'](
            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def image_message(types, t, frame_id, rgb):
    """sensor_msgs/Image, rgb8, from an (H, W, 3) uint8 array."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w = rgb.shape[:2]
    return types['sensor_msgs/msg/Image'](
        header=header(types, t, frame_id), height=h, width=w, encoding='rgb8',
        is_bigendian=0, step=w * 3, data=rgb.reshape(-1))


#: what ``--image-format`` can choose: raw sensor_msgs/Image or a CompressedImage codec
IMAGE_FORMATS = ('raw', 'jpeg', 'png')


def compressed_image_message(types, t, frame_id, rgb, codec='jpeg', quality=90):
    """sensor_msgs/CompressedImage from an (H, W, 3) uint8 RGB array.

    JPEG (``quality``) or PNG bytes written by OpenCV, ``format`` as image_transport's
    compressed publisher sets it (``'rgb8; jpeg compressed bgr8'``).
    """
    import cv2
    if codec not in ('jpeg', 'png'):
        raise BagError(f"codec must be 'jpeg' or 'png', got {codec!r}")
    bgr = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8)[:, :, ::-1])
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if codec == 'jpeg' else []
    ok, enc = cv2.imencode('.jpg' if codec == 'jpeg' else '.png', bgr, params)
    if not ok:
        raise BagError(f'{codec} encoding of a frame failed')
    return types['sensor_msgs/msg/CompressedImage'](
        header=header(types, t, frame_id), format=f'rgb8; {codec} compressed bgr8',
        data=enc.reshape(-1))


def camera_info_message(types, t, frame_id, width, height, fx, fy, cx, cy):
    """sensor_msgs/CameraInfo of an undistorted pinhole camera."""
    roi = types['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0,
                                                    width=0, do_rectify=False)
    k = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64)
    p = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64)
    return types['sensor_msgs/msg/CameraInfo'](
        header=header(types, t, frame_id), height=height, width=width,
        distortion_model='plumb_bob', d=np.zeros(5), k=k, r=np.eye(3).ravel(), p=p,
        binning_x=0, binning_y=0, roi=roi)


def convert_bag(src, dst, storage='mcap', overwrite=False):
    """Copy any readable bag (ROS 1 included) into a rosbag2 bag of ``storage``.

    :returns: number of messages written.
    """
    n = 0
    with BagSource(src) as bag, BagWriter(dst, storage, overwrite) as out:
        names = bag.select()
        for name in names:
            info = bag.topics[name]
            q = info.qos[0] if info.qos else qos_profile(True, 1 if info.latching else 10,
                                                         info.latching)
            out.add_topic(name, info.msgtype, q)
        for topic, _typ, t, data, err in bag.messages(names):
            if data is None:
                raise BagError(f'cannot convert a message on {topic}: {err}')
            out.write_raw(topic, t, data)
            n += 1
    return n


def stamp_seconds(msg):
    """header.stamp of a rosbags message in s."""
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
