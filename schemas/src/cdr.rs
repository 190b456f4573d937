//! ROS 2 CDR encoding and decoding of the message types in [`crate::msg`].
//!
//! A serialised ROS 2 message is a 4-byte *encapsulation header* followed by the message in
//! plain CDR. The header is `00 01 00 00` for CDR little-endian (what we write) and `00 00 00 00`
//! for CDR big-endian (which we also read). Alignment of multi-byte values is relative to the
//! first byte *after* the header: [`encode_into`] writes the header into the buffer first and then
//! serialises the message into the same buffer with a fresh CDR writer, whose byte count starts
//! at zero there.
//!
//! CDR rules that matter for our types: integers and floats are aligned to their size (`f64` to
//! 8), strings are a `u32` byte length that counts a trailing NUL, the bytes, then the NUL;
//! sequences (`T[]`) are a `u32` element count followed by the elements; nested messages add no
//! framing of their own.

use byteorder::{BigEndian, ByteOrder, LittleEndian};

use crate::SchemaError;

/// The encapsulation header of CDR little-endian, the encoding we write.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// The encapsulation header of CDR big-endian (read, never written).
pub const CDR_BE_HEADER: [u8; 4] = [0x00, 0x00, 0x00, 0x00];

/// MCAP `message_encoding` of a channel carrying these bytes.
pub const MESSAGE_ENCODING: &str = "cdr";

/// MCAP `schema.encoding` of [`RosMessage::schema_text`].
pub const SCHEMA_ENCODING: &str = "ros2msg";

/// How many bytes may follow a decoded message before it is an error. Some ROS 2 serialisers pad
/// a message to a multiple of 4 bytes; more than that means the bytes are of another type.
pub const MAX_TRAILING_PADDING: usize = 3;

/// A ROS 2 message type: serde for the CDR bytes, its ROS name and its `ros2msg` definition.
pub trait RosMessage: serde::Serialize + serde::de::DeserializeOwned {
    /// ROS 2 type name as rosbag2 writes it, e.g. "sensor_msgs/msg/JointState".
    const TYPE_NAME: &'static str;

    /// Full `ros2msg` schema text for MCAP: the type's own .msg text, then for every dependency
    /// a line of 80 '=', "MSG: pkg/Type", its text — exactly as rosbag2 stores it.
    ///
    /// Built once from the `.msg` files in `schemas/msg/` (see
    /// [`crate::dynamic::full_text`]).
    fn schema_text() -> &'static str;
}

/// Byte order of a CDR payload, from its encapsulation header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endianness {
    /// CDR little-endian (`00 01` header).
    Little,
    /// CDR big-endian (`00 00` header).
    Big,
}

/// Checks the encapsulation header of `bytes` and returns the byte order and the payload after
/// the header. `type_name` only names the type in the error.
pub fn split_header<'a>(
    type_name: &str,
    bytes: &'a [u8],
) -> Result<(Endianness, &'a [u8]), SchemaError> {
    let Some((header, payload)) = bytes.split_first_chunk::<4>() else {
        return Err(SchemaError::decode(
            type_name,
            format!(
                "got {} bytes, fewer than the 4-byte CDR encapsulation header",
                bytes.len()
            ),
        ));
    };
    match [header[0], header[1]] {
        [0x00, 0x01] => Ok((Endianness::Little, payload)),
        [0x00, 0x00] => Ok((Endianness::Big, payload)),
        [a, b] => Err(SchemaError::decode(
            type_name,
            format!(
                "unsupported CDR encapsulation {a:02x} {b:02x}: expected 00 01 (CDR little-endian) \
                 or 00 00 (CDR big-endian); XCDR2 and parameter lists are not supported"
            ),
        )),
    }
}

/// Encodes `msg` into `buf` (cleared first, capacity kept): the CDR little-endian encapsulation
/// header `00 01 00 00`, then the message.
///
/// Reuse one buffer per stream to encode without allocating once it has grown.
pub fn encode_into<M: RosMessage>(msg: &M, buf: &mut Vec<u8>) -> Result<(), SchemaError> {
    buf.clear();
    buf.extend_from_slice(&CDR_LE_HEADER);
    // A fresh serializer counts bytes from here, so alignment is relative to after the header.
    cdr_encoding::to_writer::<M, LittleEndian, _>(&mut *buf, msg).map_err(|e| SchemaError::Encode {
        type_name: M::TYPE_NAME.to_owned(),
        reason: e.to_string(),
    })
}

/// Encodes `msg` into a new buffer; see [`encode_into`].
pub fn encode<M: RosMessage>(msg: &M) -> Result<Vec<u8>, SchemaError> {
    let mut buf = Vec::new();
    encode_into(msg, &mut buf)?;
    Ok(buf)
}

/// Decodes a message from CDR bytes (with encapsulation header, little- or big-endian).
///
/// Never panics on arbitrary bytes: a short, corrupt or foreign buffer is a
/// [`SchemaError::Decode`] that names `M::TYPE_NAME`. Memory use is bounded by the input length
/// (every sequence element takes at least one input byte).
pub fn decode<M: RosMessage>(bytes: &[u8]) -> Result<M, SchemaError> {
    let (endianness, payload) = split_header(M::TYPE_NAME, bytes)?;
    match endianness {
        Endianness::Little => decode_payload::<M, LittleEndian>(payload),
        Endianness::Big => decode_payload::<M, BigEndian>(payload),
    }
}

fn decode_payload<M: RosMessage, BO: ByteOrder>(payload: &[u8]) -> Result<M, SchemaError> {
    let (msg, used) = cdr_encoding::from_bytes::<M, BO>(payload).map_err(|e| {
        let reason = match e {
            cdr_encoding::Error::Eof => format!(
                "unexpected end of input after the {}-byte payload (truncated, or another type)",
                payload.len()
            ),
            other => other.to_string(),
        };
        SchemaError::decode(M::TYPE_NAME, reason)
    })?;
    check_trailing(M::TYPE_NAME, payload.len(), used)?;
    Ok(msg)
}

/// Rejects more than [`MAX_TRAILING_PADDING`] bytes after a decoded payload.
pub(crate) fn check_trailing(
    type_name: &str,
    payload_len: usize,
    used: usize,
) -> Result<(), SchemaError> {
    let trailing = payload_len.saturating_sub(used);
    if trailing > MAX_TRAILING_PADDING {
        return Err(SchemaError::decode(
            type_name,
            format!(
                "{trailing} bytes left over after the message ended at payload byte {used} \
                 (bytes of another type?)"
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use proptest::prelude::*;

    use super::*;
    use crate::msg::{EpisodeMeta, Header, Image, JointState, StringMsg, Time};

    fn hex(bytes: &[u8]) -> String {
        bytes
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect::<Vec<_>>()
            .join(" ")
    }

    #[test]
    fn string_msg_known_bytes() {
        let bytes = encode(&StringMsg {
            data: "hi".to_owned(),
        })
        .unwrap();
        // header | u32 length 3 (incl. NUL) | 'h' 'i' NUL
        assert_eq!(hex(&bytes), "00 01 00 00 03 00 00 00 68 69 00");
        assert_eq!(decode::<StringMsg>(&bytes).unwrap().data, "hi");
    }

    #[test]
    fn joint_state_known_bytes() {
        let msg = JointState {
            header: Header {
                stamp: Time { sec: 1, nanosec: 2 },
                frame_id: "w".to_owned(),
            },
            name: vec!["j1".to_owned()],
            position: vec![1.0],
            velocity: vec![],
            effort: vec![-2.0],
        };
        let bytes = encode(&msg).unwrap();
        // Offsets are relative to the payload (after the 4-byte header).
        #[rustfmt::skip]
        let expected: Vec<u8> = vec![
            0x00, 0x01, 0x00, 0x00,                         // CDR LE encapsulation
            0x01, 0x00, 0x00, 0x00,                         // 0: stamp.sec = 1
            0x02, 0x00, 0x00, 0x00,                         // 4: stamp.nanosec = 2
            0x02, 0x00, 0x00, 0x00, b'w', 0x00,             // 8: frame_id "w" (len 2 incl. NUL)
            0x00, 0x00,                                     // 14: pad to 4
            0x01, 0x00, 0x00, 0x00,                         // 16: name: 1 element
            0x03, 0x00, 0x00, 0x00, b'j', b'1', 0x00,       // 20: "j1" (len 3)
            0x00,                                           // 27: pad to 4
            0x01, 0x00, 0x00, 0x00,                         // 28: position: 1 element
            0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf0, 0x3f, // 32: 1.0 (already 8-aligned)
            0x00, 0x00, 0x00, 0x00,                         // 40: velocity: 0 elements
            0x01, 0x00, 0x00, 0x00,                         // 44: effort: 1 element
            0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xc0, // 48: -2.0 (8-aligned)
        ];
        assert_eq!(hex(&bytes), hex(&expected));
        assert_eq!(decode::<JointState>(&bytes).unwrap(), msg);
    }

    #[test]
    fn f64_alignment_is_relative_to_after_the_header() {
        let msg = JointState {
            name: vec!["abcde".to_owned()],
            position: vec![0.5],
            ..JointState::default()
        };
        let bytes = encode(&msg).unwrap();
        let payload = &bytes[4..];
        // Payload offsets: stamp 0..8, frame_id "" (len 1, NUL) 8..13, pad to 16, name count
        // 16..20, "abcde" (len 6) 20..30, pad to 32, position count 32..36, pad to 40, 0.5 at
        // 40..48. Aligning relative to the buffer start instead would put 0.5 at 36.
        assert_eq!(payload.len(), 56);
        assert_eq!(&payload[32..36], &[1, 0, 0, 0]);
        assert_eq!(&payload[36..40], &[0, 0, 0, 0]);
        assert_eq!(&payload[40..48], &0.5f64.to_le_bytes());
    }

    #[test]
    fn reused_buffer_is_cleared() {
        let mut buf = vec![0xAA; 100];
        encode_into(
            &StringMsg {
                data: String::new(),
            },
            &mut buf,
        )
        .unwrap();
        assert_eq!(hex(&buf), "00 01 00 00 01 00 00 00 00");
    }

    #[test]
    fn big_endian_is_read() {
        let bytes = [
            0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x03, b'h', b'i', 0x00,
        ];
        assert_eq!(decode::<StringMsg>(&bytes).unwrap().data, "hi");
    }

    #[test]
    fn header_errors_are_clear() {
        let e = decode::<StringMsg>(&[0x00, 0x01]).unwrap_err().to_string();
        assert!(
            e.starts_with("cannot decode std_msgs/msg/String: got 2 bytes"),
            "{e}"
        );
        let e = decode::<StringMsg>(&[0x00, 0x07, 0, 0, 1, 0, 0, 0, 0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("unsupported CDR encapsulation 00 07"), "{e}");
    }

    #[test]
    fn trailing_padding_tolerated_but_not_more() {
        let mut bytes = encode(&StringMsg {
            data: "hi".to_owned(),
        })
        .unwrap();
        bytes.push(0); // pad to a multiple of 4, as some serialisers do
        assert!(decode::<StringMsg>(&bytes).is_ok());
        bytes.extend_from_slice(&[0; 8]);
        let e = decode::<StringMsg>(&bytes).unwrap_err().to_string();
        assert!(e.contains("9 bytes left over"), "{e}");
    }

    #[test]
    fn wrong_type_is_an_error() {
        let bytes = encode(&sample_joint_state()).unwrap();
        let e = decode::<Image>(&bytes).unwrap_err().to_string();
        assert!(e.starts_with("cannot decode sensor_msgs/msg/Image:"), "{e}");
    }

    #[test]
    fn huge_sequence_length_is_an_error_not_an_allocation() {
        // JointState with an empty header and name count 0xFFFFFFFF, then nothing.
        let mut bytes = CDR_LE_HEADER.to_vec();
        bytes.extend_from_slice(&[0; 8]); // stamp
        bytes.extend_from_slice(&[1, 0, 0, 0, 0, 0, 0, 0]); // frame_id "" + pad
        bytes.extend_from_slice(&[0xFF; 4]); // name count
        let e = decode::<JointState>(&bytes).unwrap_err().to_string();
        assert!(e.contains("end of input"), "{e}");
        // Same for the float64[] and uint8[] sequences and for strings.
        let mut bytes = encode(&JointState::default()).unwrap();
        bytes[20..24].copy_from_slice(&[0xFF; 4]); // position count
        assert!(decode::<JointState>(&bytes).is_err());
        let mut bytes = encode(&Image::default()).unwrap();
        let n = bytes.len();
        bytes[n - 4..].copy_from_slice(&[0xFF; 4]); // data length
        assert!(decode::<Image>(&bytes).is_err());
        let bytes = [0x00, 0x01, 0x00, 0x00, 0xFF, 0xFF, 0xFF, 0xFF, b'h'];
        assert!(decode::<StringMsg>(&bytes).is_err());
    }

    pub(crate) fn sample_joint_state() -> JointState {
        JointState {
            header: Header {
                stamp: Time::from_nanos(1_500_000_123),
                frame_id: "follower".to_owned(),
            },
            name: vec![
                "joint1".to_owned(),
                "joint2".to_owned(),
                "gripper".to_owned(),
            ],
            position: vec![0.1, -0.2, 0.3],
            velocity: vec![1.5, 2.5, -3.5],
            effort: vec![0.01, 0.02, -0.03],
        }
    }

    pub(crate) fn sample_image() -> Image {
        Image {
            header: Header {
                stamp: Time { sec: 7, nanosec: 9 },
                frame_id: "overhead".to_owned(),
            },
            height: 2,
            width: 3,
            encoding: "rgb8".to_owned(),
            is_bigendian: 0,
            step: 9,
            data: (0u8..18).collect(),
        }
    }

    pub(crate) fn sample_episode_meta() -> EpisodeMeta {
        EpisodeMeta {
            schema_version: crate::SCHEMA_VERSION.to_owned(),
            task: "cup_stacking".to_owned(),
            robot_model: "open_manipulator_x".to_owned(),
            robot_id: "cell-3".to_owned(),
            instruction: "softly grasp the cup".to_owned(),
            mode: "teleop".to_owned(),
            seed: 0x0123_4567_89AB_CDEF,
            finished: true,
            joint_rate_hz: 1000.0,
            camera_rate_hz: 100.0,
            camera_names: vec!["overhead".to_owned(), "side".to_owned()],
            camera_width: 64,
            camera_height: 48,
            robot_spec_json: r#"{"model":"x"}"#.to_owned(),
            controller_config_json: "{}".to_owned(),
            stage_names: vec!["pick".to_owned(), "move".to_owned(), "place".to_owned()],
            stage_reached: vec![true, true, false],
            stage_time_s: vec![1.25, 2.5, f64::NAN],
            success: false,
            duration_s: 12.0,
            grasp_start_s: 0.75,
            grasp_end_s: f64::NAN,
        }
    }

    /// `PartialEq` with NaN == NaN, through the bit patterns of the CDR encoding.
    fn same_bytes<M: RosMessage>(a: &M, b: &M) -> bool {
        encode(a).unwrap() == encode(b).unwrap()
    }

    fn round_trip<M: RosMessage + PartialEq + std::fmt::Debug>(msg: &M) {
        let bytes = encode(msg).unwrap();
        assert_eq!(&bytes[..4], &CDR_LE_HEADER);
        let back: M = decode(&bytes).unwrap();
        assert!(same_bytes(msg, &back), "{msg:?} != {back:?}");
        // Every strict prefix is an error (truncation), never a panic.
        for n in 0..bytes.len() {
            let e = decode::<M>(&bytes[..n]).unwrap_err().to_string();
            assert!(e.contains(M::TYPE_NAME), "{e}");
        }
    }

    #[test]
    fn round_trips() {
        round_trip(&Time {
            sec: -2,
            nanosec: 300_000_000,
        });
        round_trip(&Header {
            stamp: Time { sec: 3, nanosec: 4 },
            frame_id: "base_link".to_owned(),
        });
        round_trip(&sample_joint_state());
        round_trip(&JointState::default());
        round_trip(&sample_image());
        round_trip(&StringMsg {
            data: "strongly grasp the cup ✓".to_owned(),
        });
        round_trip(&sample_episode_meta());
        round_trip(&EpisodeMeta::default());
    }

    fn arbitrary_decode_is_an_error_or_ok<M: RosMessage>(bytes: &[u8]) {
        if let Err(e) = decode::<M>(bytes) {
            let text = e.to_string();
            assert!(text.contains(M::TYPE_NAME), "{text}");
        }
    }

    fn all_types(bytes: &[u8]) {
        arbitrary_decode_is_an_error_or_ok::<Time>(bytes);
        arbitrary_decode_is_an_error_or_ok::<Header>(bytes);
        arbitrary_decode_is_an_error_or_ok::<JointState>(bytes);
        arbitrary_decode_is_an_error_or_ok::<Image>(bytes);
        arbitrary_decode_is_an_error_or_ok::<StringMsg>(bytes);
        arbitrary_decode_is_an_error_or_ok::<EpisodeMeta>(bytes);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn decode_never_panics_on_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
            all_types(&bytes);
        }

        #[test]
        fn decode_never_panics_behind_a_valid_header(
            le in any::<bool>(),
            body in proptest::collection::vec(any::<u8>(), 0..256),
        ) {
            let mut bytes = if le { CDR_LE_HEADER.to_vec() } else { CDR_BE_HEADER.to_vec() };
            bytes.extend_from_slice(&body);
            all_types(&bytes);
        }

        #[test]
        fn decode_never_panics_on_corrupted_messages(
            which in 0usize..3,
            flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
            cut in any::<prop::sample::Index>(),
        ) {
            let mut bytes = match which {
                0 => encode(&sample_joint_state()).unwrap(),
                1 => encode(&sample_image()).unwrap(),
                _ => encode(&sample_episode_meta()).unwrap(),
            };
            for (i, v) in flips {
                let i = i.index(bytes.len());
                bytes[i] = v;
            }
            let n = cut.index(bytes.len() + 1);
            all_types(&bytes[..n]);
        }
    }
}
