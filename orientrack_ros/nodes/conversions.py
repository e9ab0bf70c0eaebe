"""The one place where ROS message fields are read and written."""

import math
import struct

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import QuaternionStamped, Vector3Stamped
from sensor_msgs.msg import Imu


def stamp_to_sec(stamp):
    """builtin_interfaces/Time to float seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def sec_to_stamp(t):
    """Float seconds to builtin_interfaces/Time."""
    sec = math.floor(t)
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return Time(sec=int(sec), nanosec=nsec)


def imu_arrays(msg):
    """(gyro (3,), accel (3,)) float arrays of a sensor_msgs/Imu."""
    w, a = msg.angular_velocity, msg.linear_acceleration
    return np.array([w.x, w.y, w.z]), np.array([a.x, a.y, a.z])


def imu_fields_marked_absent(msg):
    """Names of the fields whose covariance[0] is -1 ("not provided", REP-145)."""
    out = []
    if msg.angular_velocity_covariance[0] == -1.0:
        out.append('angular_velocity')
    if msg.linear_acceleration_covariance[0] == -1.0:
        out.append('linear_acceleration')
    return out


def make_imu(msg_in, q, cov_world, gyro_corrected, accel=None):
    """Build the output sensor_msgs/Imu.

    It has the input's header, accel (or ``accel``, the input rescaled) and accel
    covariance, our orientation and its covariance (row-major 3x3 about world axes) and
    the bias-corrected angular velocity.
    """
    out = Imu()
    out.header = msg_in.header
    out.orientation.x, out.orientation.y = float(q[0]), float(q[1])
    out.orientation.z, out.orientation.w = float(q[2]), float(q[3])
    out.orientation_covariance = [float(v) for v in np.ravel(cov_world)]
    out.angular_velocity.x = float(gyro_corrected[0])
    out.angular_velocity.y = float(gyro_corrected[1])
    out.angular_velocity.z = float(gyro_corrected[2])
    out.angular_velocity_covariance = msg_in.angular_velocity_covariance
    if accel is None:
        out.linear_acceleration = msg_in.linear_acceleration
    else:
        out.linear_acceleration.x, out.linear_acceleration.y, out.linear_acceleration.z = (
            float(v) for v in accel)
    out.linear_acceleration_covariance = msg_in.linear_acceleration_covariance
    return out


# Serialized (CDR, little endian) sensor_msgs/Imu and geometry_msgs/QuaternionStamped:
# ukf_node takes and publishes the bytes, which saves building Python messages at kHz.
# After the 4-byte encapsulation header: stamp (int32 sec, uint32 nanosec), frame_id
# (uint32 length with the NUL, bytes), padding to 8, then the float64 fields.
_HEAD = struct.Struct('<iII')
#: float64 offsets of the Imu fields after the header
IMU_ORIENTATION, IMU_ORIENTATION_COV, IMU_GYRO, IMU_GYRO_COV, IMU_ACCEL, IMU_ACCEL_COV = (
    0, 4, 13, 16, 25, 28)
IMU_DOUBLES = 37


def _doubles_start(frame_len):
    return 4 + ((12 + frame_len + 7) & ~7)


def imu_from_cdr(buf):
    """Parse a serialized sensor_msgs/Imu.

    Returns ``(sec, nanosec, frame_id, values, start, buf)``: ``values`` a tuple of the
    37 float64 fields (offsets ``IMU_*``), ``start`` their byte offset in ``buf`` (for
    :func:`imu_cdr_with`); ``buf`` is the input, or its little-endian re-serialisation
    (big-endian data goes through rclpy).

    :raises ValueError: the bytes are too short for their own header.
    """
    if len(buf) < 16 or buf[1] != 1:   # not little-endian CDR: let rclpy read it
        from rclpy.serialization import deserialize_message, serialize_message
        from sensor_msgs.msg import Imu
        buf = serialize_message(deserialize_message(buf, Imu))
    sec, nsec, n = _HEAD.unpack_from(buf, 4)
    start = _doubles_start(n)
    if n < 1 or len(buf) < start + IMU_DOUBLES * 8:
        raise ValueError(f'serialized Imu of {len(buf)} bytes with a {n}-byte frame_id')
    frame = bytes(buf[16:15 + n]).decode('utf-8', 'replace')
    return sec, nsec, frame, _UNPACK_DOUBLES(buf, start), start, buf


_UNPACK_DOUBLES = struct.Struct(f'<{IMU_DOUBLES}d').unpack_from


def imu_cdr_with(buf, start, q, cov_world_flat, gyro_corrected, accel=None):
    """Serialize the output Imu, as :func:`make_imu` builds it.

    That is ``buf`` (the input) with our orientation, its covariance (9,) about the
    world axes and the bias-corrected rate; header, covariances and the accel kept (or
    replaced by ``accel``, e.g. rescaled by ``accel_scale``).
    """
    out = bytearray(buf)
    # orientation (4) and its covariance (9) are contiguous; the gyro follows them
    _PACK_Q_COV(out, start + 8 * IMU_ORIENTATION, *q, *cov_world_flat)
    _PACK_3(out, start + 8 * IMU_GYRO, *gyro_corrected)
    if accel is not None:
        _PACK_3(out, start + 8 * IMU_ACCEL, *accel)
    return bytes(out)


_PACK_Q_COV = struct.Struct('<13d').pack_into
_PACK_3 = struct.Struct('<3d').pack_into


class QuaternionStampedCdr:
    """Serialized geometry_msgs/QuaternionStamped for one frame_id, stamp and q patched in."""

    def __init__(self, frame_id):
        from rclpy.serialization import serialize_message
        m = QuaternionStamped()
        m.header.frame_id = frame_id
        self.frame_id = frame_id
        self._tmpl = bytearray(serialize_message(m))
        self._start = _doubles_start(len(frame_id.encode('utf-8')) + 1)

    def make(self, sec, nanosec, q):
        """Bytes of the message with this stamp and (4,) quaternion x, y, z, w."""
        out = bytearray(self._tmpl)
        struct.pack_into('<iI', out, 4, sec, nanosec)
        struct.pack_into('<4d', out, self._start, q[0], q[1], q[2], q[3])
        return bytes(out)


def make_quaternion_stamped(header_stamp, frame_id, q):
    """geometry_msgs/QuaternionStamped."""
    out = QuaternionStamped()
    out.header.stamp = header_stamp
    out.header.frame_id = frame_id
    out.quaternion.x, out.quaternion.y = float(q[0]), float(q[1])
    out.quaternion.z, out.quaternion.w = float(q[2]), float(q[3])
    return out


def make_rpy(header_stamp, frame_id, rpy):
    """geometry_msgs/Vector3Stamped holding roll, pitch, yaw in rad."""
    out = Vector3Stamped()
    out.header.stamp = header_stamp
    out.header.frame_id = frame_id
    out.vector.x, out.vector.y, out.vector.z = (float(v) for v in rpy)
    return out


def quaternion_of(msg):
    """(4,) x, y, z, w of a geometry_msgs/QuaternionStamped or sensor_msgs/Imu."""
    q = msg.quaternion if hasattr(msg, 'quaternion') else msg.orientation
    return np.array([q.x, q.y, q.z, q.w])


def diagnostic_status(name, hardware_id, level, message, values):
    """diagnostic_msgs/DiagnosticStatus from a dict of values."""
    st = DiagnosticStatus()
    st.name = name
    st.hardware_id = hardware_id
    st.level = level
    st.message = message
    st.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
    return st


#: channels of the image encodings the mosaic accepts
ENCODINGS = {'rgb8': 3, 'bgr8': 3, 'mono8': 1, 'rgba8': 4, 'bgra8': 4}


class BadImage(ValueError):
    """An Image message that cannot be used; ``reason`` is the drop counter key."""

    def __init__(self, reason, detail):
        super().__init__(detail)
        self.reason = reason


def image_to_rgb(msg):
    """(h, w, 3) uint8 RGB array of a sensor_msgs/Image, honouring ``step``.

    :raises BadImage: unknown encoding, zero size, step too small, data shorter or
        longer than ``step * height``.
    """
    ch = ENCODINGS.get(msg.encoding)
    if ch is None:
        raise BadImage('unknown_encoding', f'encoding {msg.encoding!r} is not one of '
                       f'{sorted(ENCODINGS)}')
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0:
        raise BadImage('zero_size', f'image is {w}x{h}')
    if step < w * ch:
        raise BadImage('bad_step', f'step {step} < width {w} x {ch} bytes')
    data = np.frombuffer(msg.data, dtype=np.uint8) if not isinstance(msg.data, np.ndarray) \
        else msg.data.view(np.uint8)
    if data.size != step * h:
        raise BadImage('bad_data_size', f'data has {data.size} bytes, header says '
                       f'{step} x {h} = {step * h}')
    img = data.reshape(h, step)[:, :w * ch].reshape(h, w, ch)
    if msg.encoding == 'rgb8':
        return np.ascontiguousarray(img)
    if msg.encoding == 'bgr8':
        return np.ascontiguousarray(img[:, :, ::-1])
    if msg.encoding == 'mono8':
        return np.ascontiguousarray(np.repeat(img, 3, axis=2))
    if msg.encoding == 'rgba8':
        return np.ascontiguousarray(img[:, :, :3])
    return np.ascontiguousarray(img[:, :, 2::-1])   # bgra8


def make_image(stamp, frame_id, img):
    """sensor_msgs/Image from (h, w, 3) uint8 RGB (rgb8) or (h, w) uint8 (mono8)."""
    from sensor_msgs.msg import Image
    out = Image()
    out.header.stamp = stamp
    out.header.frame_id = frame_id
    out.height, out.width = int(img.shape[0]), int(img.shape[1])
    out.encoding = 'rgb8' if img.ndim == 3 else 'mono8'
    out.is_bigendian = 0
    out.step = out.width * (3 if img.ndim == 3 else 1)
    out.data = np.ascontiguousarray(img).tobytes()
    return out


def camera_info_intrinsics(msg):
    """(width, height, fx, fy, cx, cy) of a sensor_msgs/CameraInfo, or None if K is unset."""
    k = list(msg.k)
    if len(k) != 9 or k[0] <= 0 or k[4] <= 0:
        return None
    return int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]), float(k[5])


#: largest decoded image accepted from a compressed payload (its header is read first, so a
#: small payload that claims a huge image is dropped before any memory is allocated)
MAX_DECODED_PIXELS = 64 * 1024 * 1024

#: codecs of image_transport's ``compressed`` plugin (and of drivers that set only these)
CODECS = ('jpeg', 'png')


def compressed_codec(fmt):
    """Codec of a sensor_msgs/CompressedImage ``format``: 'jpeg', 'png' or '' (sniff).

    Accepts image_transport's ``'<encoding>; <codec> compressed <encoding>'`` and the bare
    ``'jpeg'``, ``'jpg'``, ``'png'`` (any case) that many drivers send.

    :raises BadImage: ``unsupported_format`` (compressedDepth, 16-bit, another codec).
    """
    text = fmt.strip().lower()
    if not text:
        return ''
    head, _, tail = text.partition(';')
    spec = tail.strip() if tail else head
    words = spec.replace('compressed', ' ').split()
    codec = words[0] if words else ''
    codec = 'jpeg' if codec == 'jpg' else codec
    target = words[1] if len(words) > 1 else ''
    if codec not in CODECS or (target and target not in ENCODINGS):
        raise BadImage('unsupported_format', f'format {fmt!r}: only 8-bit jpeg and png '
                       f'(image_transport compressed) are decoded')
    return codec


def _declared_size(data):
    """(width, height) from a PNG or JPEG header, or None when it holds neither."""
    import struct
    if data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) >= 24:
        w, h = struct.unpack('>II', data[16:24])
        return int(w), int(h)
    if data[:2] != b'\xff\xd8':
        return None
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        seg = struct.unpack('>H', data[i + 2:i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack('>HH', data[i + 5:i + 9])
            return int(w), int(h)
        i += 2 + seg
    return None


def compressed_to_rgb(msg):
    """(h, w, 3) uint8 RGB array of a sensor_msgs/CompressedImage (JPEG or PNG, OpenCV).

    :raises BadImage: ``unsupported_format``, ``empty_payload``, ``not_an_image`` (neither
        a PNG nor a JPEG header), ``codec_mismatch`` (a PNG in a jpeg message or the
        reverse), ``image_too_large``, ``undecodable`` (corrupt or truncated data),
        ``unsupported_depth`` (16-bit).
    """
    import cv2
    codec = compressed_codec(msg.format)
    data = msg.data
    buf = (data.view(np.uint8) if isinstance(data, np.ndarray)
           else np.frombuffer(bytes(data), dtype=np.uint8))
    if buf.size == 0:
        raise BadImage('empty_payload', 'data is empty')
    head = bytes(buf[:65536])
    found = 'png' if head[:4] == b'\x89PNG' else 'jpeg' if head[:2] == b'\xff\xd8' else None
    if found is None:
        raise BadImage('not_an_image', f'{buf.size} bytes that start with neither a PNG nor '
                       f'a JPEG signature (format {msg.format!r})')
    if codec and found != codec:
        raise BadImage('codec_mismatch', f'format says {codec}, data is {found}')
    size = _declared_size(head)
    if size is not None and (size[0] * size[1] > MAX_DECODED_PIXELS or 0 in size):
        raise BadImage('image_too_large' if 0 not in size else 'zero_size',
                       f'header says {size[0]}x{size[1]}')
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise BadImage('undecodable', f'{found} data of {buf.size} bytes cannot be decoded '
                       f'(corrupt or truncated)')
    if img.dtype != np.uint8:
        raise BadImage('unsupported_depth', f'decoded {img.dtype}: only 8-bit images')
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(np.repeat(img[:, :, :1], 3, axis=2))


def make_compressed_image(stamp, frame_id, rgb, quality=90):
    """sensor_msgs/CompressedImage, JPEG, from (h, w, 3) uint8 RGB.

    ``format`` is ``'rgb8; jpeg compressed bgr8'``, as image_transport's compressed
    publisher writes it, so ``image_transport`` republishers and rqt decode it.
    """
    import cv2
    from sensor_msgs.msg import CompressedImage
    ok, enc = cv2.imencode('.jpg', np.ascontiguousarray(rgb[:, :, ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError('JPEG encoding failed')
    out = CompressedImage()
    out.header.stamp = stamp
    out.header.frame_id = frame_id
    out.format = 'rgb8; jpeg compressed bgr8'
    out.data = enc.tobytes()
    return out
