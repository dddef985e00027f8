#!/usr/bin/env python3
"""Write the ROS 2 test bags (MCAP) in tests/data/ from the shipped KITTI OXTS excerpt.

An independent writer for driftcast's MCAP reader: PyPI `mcap` (the MCAP container) and
`mcap-ros2-support` (the CDR serialiser driven by the .msg definitions below). Set up:

    python3 -m venv /var/tmp/bags-venv
    /var/tmp/bags-venv/bin/pip install mcap==1.6.0 mcap-ros2-support==0.6.0 zstandard lz4
    /var/tmp/bags-venv/bin/python scripts/make-test-bags.py

Each OXTS frame of 2011_09_26_drive_0001_sync becomes, at its timestamps.txt stamp:
  /odom        nav_msgs/Odometry: orientation from roll/pitch/yaw (z-y-x), twist.linear = (vf, -vl)
               (KITTI's vl is rightward in the data, ROS's y is left), twist.angular.z = wz,
               covariances from velacc (twist) and a fixed 1e-6 rad^2 yaw variance
  /wheel/twist geometry_msgs/TwistWithCovarianceStamped: the same twist
  /imu         sensor_msgs/Imu: angular velocity (wx, wy, wz), orientation unknown (cov[0] = -1)
  /gps/fix     sensor_msgs/NavSatFix: lat/lon/alt, status from posmode, covariance posacc^2
The bags (all small):
  kitti-0001.mcap             zstd chunks, with summary and indexes
  kitti-0001-lz4.mcap         lz4 chunks
  kitti-0001-truncated.mcap   no index or summary, uncompressed, cut at 60 % of its bytes
  kitti-0001-nan-fix.mcap     zstd; /gps/fix from 3 to 9 s after the start: status -1, NaN lat/lon
  kitti-0001-missing-fix.mcap zstd; no /gps/fix from 3 to 9 s after the start
  unsupported.mcap            only a sensor_msgs/msg/LaserScan and a std_msgs/msg/String topic
"""

import math
import os
import sys

from mcap.well_known import SchemaEncoding
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "tests", "data")
DRIVE = "2011_09_26_drive_0001_sync"

SEP = "=" * 80 + "\n"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
TIME = "int32 sec\nuint32 nanosec\n"
POINT = "float64 x\nfloat64 y\nfloat64 z\n"
QUAT = "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
VEC3 = POINT


def deps(*pairs):
    return "".join(f"{SEP}MSG: {name}\n{text}" for name, text in pairs)


COMMON = deps(("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME))
POSE_DEPS = deps(
    ("geometry_msgs/Pose", "Point position\nQuaternion orientation\n"),
    ("geometry_msgs/Point", POINT),
    ("geometry_msgs/Quaternion", QUAT),
)
TWIST_DEPS = deps(
    ("geometry_msgs/TwistWithCovariance", "Twist twist\nfloat64[36] covariance\n"),
    ("geometry_msgs/Twist", "Vector3 linear\nVector3 angular\n"),
    ("geometry_msgs/Vector3", VEC3),
)
MSGDEFS = {
    "nav_msgs/msg/Odometry": "std_msgs/Header header\nstring child_frame_id\n"
    "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n"
    + COMMON
    + deps(("geometry_msgs/PoseWithCovariance", "Pose pose\nfloat64[36] covariance\n"))
    + POSE_DEPS
    + TWIST_DEPS,
    "geometry_msgs/msg/TwistWithCovarianceStamped": "std_msgs/Header header\nTwistWithCovariance twist\n"
    + COMMON
    + TWIST_DEPS,
    "sensor_msgs/msg/Imu": "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\n"
    "float64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\n"
    "float64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\n"
    "float64[9] linear_acceleration_covariance\n"
    + COMMON
    + deps(("geometry_msgs/Quaternion", QUAT), ("geometry_msgs/Vector3", VEC3)),
    "sensor_msgs/msg/NavSatFix": "std_msgs/Header header\nNavSatStatus status\nfloat64 latitude\n"
    "float64 longitude\nfloat64 altitude\nfloat64[9] position_covariance\nuint8 position_covariance_type\n"
    + COMMON
    + deps(("sensor_msgs/NavSatStatus", "int8 status\nuint16 service\n")),
    "sensor_msgs/msg/LaserScan": "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\n"
    "float32 angle_increment\nfloat32 time_increment\nfloat32 scan_time\nfloat32 range_min\n"
    "float32 range_max\nfloat32[] ranges\nfloat32[] intensities\n" + COMMON,
    "std_msgs/msg/String": "string data\n",
}


class BagWriter:
    """mcap's Writer with mcap_ros2's CDR encoders, so that the index options can be chosen."""

    def __init__(self, path, compression, indexed=True):
        self.file = open(path, "wb")
        options = {}
        if not indexed:
            options = dict(
                index_types=IndexType.NONE,
                repeat_channels=False,
                repeat_schemas=False,
                use_statistics=False,
                use_summary_offsets=False,
            )
        self.writer = McapWriter(self.file, chunk_size=16 * 1024, compression=compression, **options)
        self.writer.start(profile="ros2", library="driftcast make-test-bags.py")
        self.schemas, self.encoders, self.channels = {}, {}, {}

    def write(self, topic, datatype, message, stamp_ns):
        if datatype not in self.schemas:
            text = MSGDEFS[datatype]
            self.schemas[datatype] = self.writer.register_schema(datatype, SchemaEncoding.ROS2, text.encode())
            self.encoders[datatype] = serialize_dynamic(datatype, text)[datatype]
        if topic not in self.channels:
            self.channels[topic] = self.writer.register_channel(topic, "cdr", self.schemas[datatype])
        self.writer.add_message(self.channels[topic], stamp_ns, self.encoders[datatype](message), stamp_ns)

    def close(self):
        self.writer.finish()
        self.file.close()


def stamp_ns(text):
    """timestamps.txt `YYYY-MM-DD HH:MM:SS.fffffffff` (UTC) to integer nanoseconds."""
    import calendar

    date, time_of_day = text.strip().split(" ")
    hms, frac = time_of_day.split(".")
    y, mo, d = (int(p) for p in date.split("-"))
    h, mi, s = (int(p) for p in hms.split(":"))
    seconds = calendar.timegm((y, mo, d, h, mi, s, 0, 0, 0))
    return seconds * 1_000_000_000 + int(frac.ljust(9, "0")[:9])


def quaternion(roll, pitch, yaw):
    """R = Rz(yaw) Ry(pitch) Rx(roll), as KITTI's OXTS angles, as (x, y, z, w)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return dict(
        x=sr * cp * cy - cr * sp * sy,
        y=cr * sp * cy + sr * cp * sy,
        z=cr * cp * sy - sr * sp * cy,
        w=cr * cp * cy + sr * sp * sy,
    )


def header(ns, frame):
    return dict(stamp=dict(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame)


def diag(n, values):
    out = [0.0] * (n * n)
    for i, v in enumerate(values):
        out[i * n + i] = v
    return out


def kitti_messages(outage=None):
    """The drive's messages; `outage` = (start_s, end_s, mode) makes the GPS fail from start_s to
    end_s after the first stamp (inclusive): mode "nan" sends status -1 with NaN latitude and
    longitude (the NMEA and u-blox drivers' convention), "missing" sends no fix at all."""
    base = os.path.join(DATA, "kitti-oxts", DRIVE)
    frames = [[float(x) for x in line.split()] for line in open(base + ".oxts.txt") if line.strip()]
    stamps = [stamp_ns(line) for line in open(base + ".timestamps.txt") if line.strip()]
    assert len(frames) == len(stamps), (len(frames), len(stamps))
    for f, ns in zip(frames, stamps):
        lat, lon, alt, roll, pitch, yaw = f[0:6]
        vf, vl = f[8], f[9]
        wx, wy, wz = f[17], f[18], f[19]
        posacc, velacc, posmode = f[23], f[24], f[27]
        twist = dict(
            twist=dict(linear=dict(x=vf, y=-vl, z=0.0), angular=dict(x=wx, y=wy, z=wz)),
            covariance=diag(6, [velacc**2, velacc**2, velacc**2, 1e-4, 1e-4, 1e-4]),
        )
        odom = dict(
            header=header(ns, "odom"),
            child_frame_id="base_link",
            pose=dict(
                pose=dict(position=dict(x=0.0, y=0.0, z=alt), orientation=quaternion(roll, pitch, yaw)),
                covariance=diag(6, [posacc**2, posacc**2, posacc**2, 1e-6, 1e-6, 1e-6]),
            ),
            twist=twist,
        )
        yield "/odom", "nav_msgs/msg/Odometry", odom, ns
        yield "/wheel/twist", "geometry_msgs/msg/TwistWithCovarianceStamped", dict(header=header(ns, "base_link"), twist=twist), ns
        imu = dict(
            header=header(ns, "imu_link"),
            orientation=dict(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=[-1.0] + [0.0] * 8,
            angular_velocity=dict(x=wx, y=wy, z=wz),
            angular_velocity_covariance=diag(3, [1e-4] * 3),
            linear_acceleration=dict(x=f[11], y=f[12], z=f[13]),
            linear_acceleration_covariance=diag(3, [1e-2] * 3),
        )
        yield "/imu", "sensor_msgs/msg/Imu", imu, ns
        status = {0: -1, 1: 0, 2: 1}.get(int(posmode), 2)
        fix = dict(
            header=header(ns, "gps"),
            status=dict(status=status, service=1),
            latitude=lat,
            longitude=lon,
            altitude=alt,
            position_covariance=diag(3, [posacc**2, posacc**2, (2 * posacc) ** 2]),
            position_covariance_type=2,
        )
        if outage is not None and outage[0] <= (ns - stamps[0]) * 1e-9 <= outage[1]:
            if outage[2] == "missing":
                continue
            fix = dict(fix, status=dict(status=-1, service=1), latitude=math.nan, longitude=math.nan)
        yield "/gps/fix", "sensor_msgs/msg/NavSatFix", fix, ns


def write(name, compression, indexed=True, outage=None):
    path = os.path.join(DATA, name)
    w = BagWriter(path, compression, indexed)
    for topic, datatype, msg, ns in kitti_messages(outage):
        w.write(topic, datatype, msg, ns)
    w.close()
    return path


def write_outage_bags():
    """The same drive with a GPS outage from 3 to 9 s: NaN fixes, or none."""
    write("kitti-0001-nan-fix.mcap", CompressionType.ZSTD, outage=(3.0, 9.0, "nan"))
    write("kitti-0001-missing-fix.mcap", CompressionType.ZSTD, outage=(3.0, 9.0, "missing"))


def main():
    write_outage_bags()
    write("kitti-0001.mcap", CompressionType.ZSTD)
    write("kitti-0001-lz4.mcap", CompressionType.LZ4)
    path = write("kitti-0001-truncated.mcap", CompressionType.NONE, indexed=False)
    data = open(path, "rb").read()
    open(path, "wb").write(data[: int(len(data) * 0.6)])

    w = BagWriter(os.path.join(DATA, "unsupported.mcap"), CompressionType.ZSTD)
    for k in range(3):
        ns = 1_317_000_000_000_000_000 + k * 100_000_000
        scan = dict(
            header=header(ns, "laser"),
            angle_min=-1.0,
            angle_max=1.0,
            angle_increment=0.5,
            time_increment=0.0,
            scan_time=0.1,
            range_min=0.1,
            range_max=30.0,
            ranges=[1.0, 2.0, 3.0, 4.0, 5.0],
            intensities=[],
        )
        w.write("/scan", "sensor_msgs/msg/LaserScan", scan, ns)
        w.write("/rosout_text", "std_msgs/msg/String", dict(data=f"message {k}"), ns)
    w.close()
    for name in sorted(os.listdir(DATA)):
        if name.endswith(".mcap"):
            print(f"{name}: {os.path.getsize(os.path.join(DATA, name))} bytes", file=sys.stderr)


if __name__ == "__main__":
    main()
