//! A small decoder for the OMG CDR encoding of the ROS 2 messages driftcast reads from bags.
//!
//! ROS 2 serialises a message as a 4-byte encapsulation header followed by the fields in
//! declaration order. Header bytes 0–1 name the representation: `00 00` CDR big-endian, `00 01`
//! CDR little-endian (the ROS 2 default), `00 06` / `00 07` XCDR2 plain big/little-endian. Each
//! primitive is aligned to its own size, counted from the end of the header, except that XCDR2
//! caps the alignment at 4. A string is a `uint32` length that counts a trailing NUL, then the
//! bytes; a fixed array (`float64[36]`) is its elements with no length. The messages here are
//! all "final" (no optional or appendable members), so XCDR2 adds no delimiter headers.
//!
//! Only the fields the conversion needs are kept; the rest are skipped with their alignment, so
//! a message is read in one pass without allocation.

use std::fmt;

/// A message that could not be decoded: where (byte offset in the message) and what.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CdrError {
    pub offset: usize,
    pub what: String,
}

impl fmt::Display for CdrError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "byte {}: {}", self.offset, self.what)
    }
}

impl std::error::Error for CdrError {}

/// Header length and the representation identifiers (OMG DDS-XTypes §7.6.3.1.2).
const ENCAPSULATION_LEN: usize = 4;

/// A cursor over one CDR-encoded message.
pub struct CdrReader<'a> {
    data: &'a [u8],
    /// Offset into `data` (the encapsulation header included).
    pos: usize,
    little_endian: bool,
    max_align: usize,
}

impl<'a> CdrReader<'a> {
    pub fn new(data: &'a [u8]) -> Result<Self, CdrError> {
        let Some(header) = data.get(..ENCAPSULATION_LEN) else {
            return Err(CdrError { offset: 0, what: format!("{} bytes is too short for a CDR header", data.len()) });
        };
        let (little_endian, max_align) = match (header[0], header[1]) {
            (0, 0) => (false, 8),
            (0, 1) => (true, 8),
            (0, 6) => (false, 4),
            (0, 7) => (true, 4),
            (a, b) => {
                return Err(CdrError {
                    offset: 0,
                    what: format!("encapsulation {a:02x} {b:02x} is not plain CDR or XCDR2 (00 00/01/06/07)"),
                })
            }
        };
        Ok(Self { data, pos: ENCAPSULATION_LEN, little_endian, max_align })
    }

    fn error(&self, what: impl Into<String>) -> CdrError {
        CdrError { offset: self.pos, what: what.into() }
    }

    #[inline]
    fn take<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
        let align = N.min(self.max_align);
        let body = self.pos - ENCAPSULATION_LEN;
        let start = self.pos + (align - body % align) % align;
        match self.data.get(start..start + N) {
            Some(bytes) => {
                self.pos = start + N;
                Ok(bytes.try_into().expect("slice of length N"))
            }
            None => Err(self.error(format!("the message ends inside a {N}-byte field"))),
        }
    }

    #[inline]
    pub fn f64(&mut self) -> Result<f64, CdrError> {
        let b = self.take::<8>()?;
        Ok(if self.little_endian { f64::from_le_bytes(b) } else { f64::from_be_bytes(b) })
    }

    #[inline]
    pub fn u32(&mut self) -> Result<u32, CdrError> {
        let b = self.take::<4>()?;
        Ok(if self.little_endian { u32::from_le_bytes(b) } else { u32::from_be_bytes(b) })
    }

    #[inline]
    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(self.u32()? as i32)
    }

    #[inline]
    pub fn u16(&mut self) -> Result<u16, CdrError> {
        let b = self.take::<2>()?;
        Ok(if self.little_endian { u16::from_le_bytes(b) } else { u16::from_be_bytes(b) })
    }

    #[inline]
    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take::<1>()?[0])
    }

    /// Skip a string (length with its NUL, then the bytes).
    pub fn skip_string(&mut self) -> Result<(), CdrError> {
        let len = self.u32()? as usize;
        if len > self.data.len() - self.pos {
            return Err(self.error(format!("a string of {len} bytes runs past the message end")));
        }
        self.pos += len;
        Ok(())
    }

    pub fn f64_array<const N: usize>(&mut self) -> Result<[f64; N], CdrError> {
        let mut out = [0.0; N];
        for slot in &mut out {
            *slot = self.f64()?;
        }
        Ok(out)
    }

    fn vector3(&mut self) -> Result<[f64; 3], CdrError> {
        self.f64_array::<3>()
    }

    /// `geometry_msgs/Quaternion` as `[x, y, z, w]`.
    fn quaternion(&mut self) -> Result<[f64; 4], CdrError> {
        self.f64_array::<4>()
    }
}

/// `builtin_interfaces/Time` of a `std_msgs/Header`; the frame id is skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Default)]
pub struct Stamp {
    pub sec: i32,
    pub nanosec: u32,
}

impl Stamp {
    /// Seconds since `origin`, exact in integers before the one conversion to `f64` (as the
    /// KITTI reader does, so that the same times give the same bits).
    pub fn seconds_since(self, origin: Stamp) -> f64 {
        (i64::from(self.sec) - i64::from(origin.sec)) as f64
            + (i64::from(self.nanosec) - i64::from(origin.nanosec)) as f64 * 1e-9
    }

    pub fn nanos(self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

fn header(r: &mut CdrReader<'_>) -> Result<Stamp, CdrError> {
    let sec = r.i32()?;
    let nanosec = r.u32()?;
    if nanosec >= 1_000_000_000 {
        return Err(r.error(format!("header.stamp.nanosec {nanosec} is not below 1e9")));
    }
    r.skip_string()?;
    Ok(Stamp { sec, nanosec })
}

/// `geometry_msgs/Pose`: position and orientation `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    pub position: [f64; 3],
    pub orientation: [f64; 4],
}

fn pose(r: &mut CdrReader<'_>) -> Result<Pose, CdrError> {
    Ok(Pose { position: r.vector3()?, orientation: r.quaternion()? })
}

/// `geometry_msgs/Twist` with its 6×6 covariance (row-major, x y z rotx roty rotz).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwistWithCovariance {
    pub linear: [f64; 3],
    pub angular: [f64; 3],
    pub covariance: [f64; 36],
}

fn twist_with_covariance(r: &mut CdrReader<'_>) -> Result<TwistWithCovariance, CdrError> {
    Ok(TwistWithCovariance { linear: r.vector3()?, angular: r.vector3()?, covariance: r.f64_array::<36>()? })
}

/// `nav_msgs/Odometry` (the child frame id skipped).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Odometry {
    pub stamp: Stamp,
    pub pose: Pose,
    pub pose_covariance: [f64; 36],
    pub twist: TwistWithCovariance,
}

pub fn odometry(data: &[u8]) -> Result<Odometry, CdrError> {
    let mut r = CdrReader::new(data)?;
    let stamp = header(&mut r)?;
    r.skip_string()?;
    let pose = pose(&mut r)?;
    let pose_covariance = r.f64_array::<36>()?;
    let twist = twist_with_covariance(&mut r)?;
    Ok(Odometry { stamp, pose, pose_covariance, twist })
}

/// `geometry_msgs/TwistWithCovarianceStamped`.
pub fn twist_stamped(data: &[u8]) -> Result<(Stamp, TwistWithCovariance), CdrError> {
    let mut r = CdrReader::new(data)?;
    let stamp = header(&mut r)?;
    Ok((stamp, twist_with_covariance(&mut r)?))
}

/// `geometry_msgs/PoseStamped` (covariance `None`) or `PoseWithCovarianceStamped`.
pub fn pose_stamped(data: &[u8], with_covariance: bool) -> Result<(Stamp, Pose, Option<[f64; 36]>), CdrError> {
    let mut r = CdrReader::new(data)?;
    let stamp = header(&mut r)?;
    let pose = pose(&mut r)?;
    let covariance = if with_covariance { Some(r.f64_array::<36>()?) } else { None };
    Ok((stamp, pose, covariance))
}

/// `sensor_msgs/Imu`: the orientation (with its covariance, `[0] = −1` when unknown) and the
/// angular velocity with its covariance; the linear acceleration is skipped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Imu {
    pub stamp: Stamp,
    pub orientation: [f64; 4],
    pub orientation_covariance: [f64; 9],
    pub angular_velocity: [f64; 3],
    pub angular_velocity_covariance: [f64; 9],
}

pub fn imu(data: &[u8]) -> Result<Imu, CdrError> {
    let mut r = CdrReader::new(data)?;
    let stamp = header(&mut r)?;
    let orientation = r.quaternion()?;
    let orientation_covariance = r.f64_array::<9>()?;
    let angular_velocity = r.vector3()?;
    let angular_velocity_covariance = r.f64_array::<9>()?;
    // Read the acceleration too, so that a message cut short is refused.
    r.vector3()?;
    r.f64_array::<9>()?;
    Ok(Imu { stamp, orientation, orientation_covariance, angular_velocity, angular_velocity_covariance })
}

/// `sensor_msgs/NavSatFix`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavSatFix {
    pub stamp: Stamp,
    /// `NavSatStatus.status`: −1 no fix, 0 fix, 1 SBAS, 2 GBAS.
    pub status: i8,
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
    /// ENU, row-major (m²).
    pub position_covariance: [f64; 9],
    /// 0 unknown, 1 approximated, 2 diagonal known, 3 known.
    pub position_covariance_type: u8,
}

pub fn nav_sat_fix(data: &[u8]) -> Result<NavSatFix, CdrError> {
    let mut r = CdrReader::new(data)?;
    let stamp = header(&mut r)?;
    let status = r.u8()? as i8;
    let _service = r.u16()?;
    let (latitude, longitude, altitude) = (r.f64()?, r.f64()?, r.f64()?);
    let position_covariance = r.f64_array::<9>()?;
    let position_covariance_type = r.u8()?;
    Ok(NavSatFix { stamp, status, latitude, longitude, altitude, position_covariance, position_covariance_type })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A minimal CDR writer for the tests, aligned like the reader (independent of it: it pads
    /// by writing zero bytes up to the next multiple).
    struct Writer {
        out: Vec<u8>,
        little: bool,
        max_align: usize,
    }

    impl Writer {
        fn new(little: bool, xcdr2: bool) -> Self {
            let kind = match (little, xcdr2) {
                (false, false) => 0,
                (true, false) => 1,
                (false, true) => 6,
                (true, true) => 7,
            };
            Self { out: vec![0, kind, 0, 0], little, max_align: if xcdr2 { 4 } else { 8 } }
        }
        fn pad(&mut self, n: usize) {
            let a = n.min(self.max_align);
            while !(self.out.len() - 4).is_multiple_of(a) {
                self.out.push(0);
            }
        }
        fn f64(&mut self, x: f64) {
            self.pad(8);
            self.out.extend(if self.little { x.to_le_bytes() } else { x.to_be_bytes() });
        }
        fn u32(&mut self, x: u32) {
            self.pad(4);
            self.out.extend(if self.little { x.to_le_bytes() } else { x.to_be_bytes() });
        }
        fn u16(&mut self, x: u16) {
            self.pad(2);
            self.out.extend(if self.little { x.to_le_bytes() } else { x.to_be_bytes() });
        }
        fn u8(&mut self, x: u8) {
            self.out.push(x);
        }
        fn string(&mut self, s: &str) {
            self.u32(s.len() as u32 + 1);
            self.out.extend(s.as_bytes());
            self.out.push(0);
        }
        fn header(&mut self, sec: i32, nanosec: u32, frame: &str) {
            self.u32(sec as u32);
            self.u32(nanosec);
            self.string(frame);
        }
    }

    #[test]
    fn odometry_round_trips_in_every_representation() {
        for (little, xcdr2) in [(true, false), (false, false), (true, true), (false, true)] {
            let mut w = Writer::new(little, xcdr2);
            // An odd-length frame id forces padding before the first float64.
            w.header(1_317_000_000, 123_456_789, "odom");
            w.string("base_link");
            for x in [1.0, 2.0, 3.0, 0.0, 0.0, 0.38268343236508984, 0.9238795325112867] {
                w.f64(x);
            }
            for i in 0..36 {
                w.f64(i as f64);
            }
            for x in [4.5, -0.25, 0.0, 0.0, 0.0, 0.125] {
                w.f64(x);
            }
            for i in 0..36 {
                w.f64(-(i as f64));
            }
            let m = odometry(&w.out).unwrap();
            assert_eq!(m.stamp, Stamp { sec: 1_317_000_000, nanosec: 123_456_789 });
            assert_eq!(m.pose.position, [1.0, 2.0, 3.0]);
            assert_eq!(m.pose.orientation[3], 0.9238795325112867);
            assert_eq!(m.pose_covariance[35], 35.0);
            assert_eq!((m.twist.linear, m.twist.angular[2]), ([4.5, -0.25, 0.0], 0.125));
            assert_eq!(m.twist.covariance[7], -7.0);
            // Cut short anywhere: an error naming the offset, never a panic.
            for cut in [0, 3, 10, w.out.len() - 1] {
                assert!(odometry(&w.out[..cut]).is_err(), "cut at {cut}");
            }
        }
    }

    #[test]
    fn nav_sat_fix_and_imu_decode() {
        let mut w = Writer::new(true, false);
        w.header(5, 6, "gps");
        w.u8(2); // status GBAS
        w.u16(1);
        w.f64(49.0);
        w.f64(8.4);
        w.f64(112.0);
        for i in 0..9 {
            w.f64(if i % 4 == 0 { 0.04 } else { 0.0 });
        }
        w.u8(2);
        let f = nav_sat_fix(&w.out).unwrap();
        assert_eq!((f.status, f.latitude, f.longitude, f.altitude), (2, 49.0, 8.4, 112.0));
        assert_eq!((f.position_covariance[4], f.position_covariance_type), (0.04, 2));

        let mut w = Writer::new(true, false);
        w.header(7, 8, "imu_link_x");
        for x in [0.0, 0.0, 0.0, 1.0] {
            w.f64(x);
        }
        w.f64(-1.0);
        for _ in 0..8 {
            w.f64(0.0);
        }
        for x in [0.01, 0.02, 0.3] {
            w.f64(x);
        }
        for _ in 0..21 {
            w.f64(0.5);
        }
        let m = imu(&w.out).unwrap();
        assert_eq!((m.orientation_covariance[0], m.angular_velocity[2]), (-1.0, 0.3));
        assert_eq!(m.angular_velocity_covariance[8], 0.5);
    }

    #[test]
    fn bad_headers_and_strings_are_refused() {
        assert!(CdrReader::new(&[1, 0, 0, 0]).is_err());
        assert!(CdrReader::new(&[0, 1]).is_err());
        let mut w = Writer::new(true, false);
        w.u32(1);
        w.u32(2);
        w.u32(1_000_000); // frame id "length" past the end
        assert!(pose_stamped(&w.out, false).unwrap_err().what.contains("string"));
        let mut w = Writer::new(true, false);
        w.header(1, 1_000_000_000, "");
        assert!(pose_stamped(&w.out, false).unwrap_err().what.contains("nanosec"));
    }
}
