//! CDR as ROS 2 sends it: a 4-byte encapsulation header (`00 01 00 00`: plain CDR, little
//! endian), then the fields in `.msg` order, each aligned to its size relative to the start of
//! the body. The serde mirror of a message must list its fields in that order (incise's shm
//! payloads do: `incise_msgs::ros::MSG_TEXTS` is tested against them).

use byteorder::LittleEndian;
use serde::{de::DeserializeOwned, Serialize};

const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

#[derive(Debug, thiserror::Error)]
pub enum CdrError {
    #[error("CDR: {0}")]
    Codec(String),
    #[error("CDR: {0} bytes is too short for the encapsulation header")]
    Short(usize),
    #[error("CDR: encapsulation {0:02x?} is not plain CDR (little or big endian)")]
    Encapsulation([u8; 4]),
}

pub fn encode<T: Serialize>(value: &T) -> Result<Vec<u8>, CdrError> {
    let body = cdr_encoding::to_vec::<T, LittleEndian>(value)
        .map_err(|e| CdrError::Codec(e.to_string()))?;
    let mut out = Vec::with_capacity(4 + body.len());
    out.extend_from_slice(&CDR_LE);
    out.extend_from_slice(&body);
    Ok(out)
}

/// [`encode`] of a surface, the same bytes written directly: the generic serializer works out
/// the padding before each of a 40k-triangle surface's 400k numbers (19 % of the recorder's time
/// in a recorded session). Its layout: three uint64 at body offsets 0, 8, 16, the sequence
/// length (uint32) at 24, then each triangle's nine float32 and its uint32 label, all 4-aligned
/// from offset 28 on, so no padding anywhere.
pub fn encode_surface(s: &incise_msgs::shm::Surface) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + 28 + 40 * s.triangles.len());
    out.extend_from_slice(&CDR_LE);
    for v in [s.seq, s.stamp_ns, s.sim_step] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&(s.triangles.len() as u32).to_le_bytes());
    for t in &s.triangles {
        for p in &t.vertices {
            for c in p {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        out.extend_from_slice(&t.label.to_le_bytes());
    }
    out
}

/// Decode a message written by any ROS 2 middleware (either byte order).
pub fn decode<T: DeserializeOwned>(data: &[u8]) -> Result<T, CdrError> {
    if data.len() < 4 {
        return Err(CdrError::Short(data.len()));
    }
    let head: [u8; 4] = [data[0], data[1], data[2], data[3]];
    let r = match [head[0], head[1]] {
        [0x00, 0x01] => cdr_encoding::from_bytes::<T, LittleEndian>(&data[4..]),
        [0x00, 0x00] => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(&data[4..]),
        _ => return Err(CdrError::Encapsulation(head)),
    };
    r.map(|(v, _)| v)
        .map_err(|e| CdrError::Codec(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use incise_msgs::ros::{Header, Time};

    /// The bytes of std_msgs/Header {stamp 1.5 s, frame "ab"}, laid out by hand: header,
    /// int32 sec, uint32 nanosec, uint32 string length (incl. NUL), "ab\0".
    #[test]
    fn matches_hand_laid_cdr() {
        let h = Header {
            stamp: Time {
                sec: 1,
                nanosec: 500_000_000,
            },
            frame_id: "ab".into(),
        };
        let want: Vec<u8> = [
            &CDR_LE[..],
            &1i32.to_le_bytes(),
            &500_000_000u32.to_le_bytes(),
            &3u32.to_le_bytes(),
            b"ab\0",
        ]
        .concat();
        assert_eq!(encode(&h).unwrap(), want);
        assert_eq!(decode::<Header>(&want).unwrap(), h);
    }

    #[test]
    fn a_surface_written_directly_is_what_the_serializer_writes() {
        use incise_msgs::shm::{Surface, SurfaceTriangle};
        for n in [0usize, 1, 7, 1000] {
            let s = Surface {
                seq: 3 + n as u64,
                stamp_ns: 1_797_730_967_369_188_000,
                sim_step: u64::MAX - n as u64,
                triangles: (0..n)
                    .map(|i| SurfaceTriangle {
                        vertices: std::array::from_fn(|a| {
                            std::array::from_fn(|b| (i * 9 + a * 3 + b) as f32 * -0.37e-3)
                        }),
                        label: (i % 7) as u32,
                    })
                    .collect(),
            };
            let direct = encode_surface(&s);
            assert_eq!(direct, encode(&s).unwrap(), "{n} triangles");
            assert_eq!(decode::<Surface>(&direct).unwrap(), s);
        }
    }

    #[test]
    fn bad_headers_are_errors() {
        assert!(matches!(decode::<Header>(&[0, 1]), Err(CdrError::Short(2))));
        assert!(matches!(
            decode::<Header>(&[9, 9, 0, 0, 1, 2, 3]),
            Err(CdrError::Encapsulation(_))
        ));
        assert!(decode::<Header>(&[0, 1, 0, 0, 1]).is_err());
    }
}
