//! Property tests of the codec against the catalog and against an independent bit-by-bit
//! model of DBC bit numbering (Vector DBC spec: Intel counts up from the LSB; Motorola starts
//! at the MSB and walks the "sawtooth": down within a byte, then to bit 7 of the next byte).

use can_protocol::candump::parse_line;
use can_protocol::dbc::{BitOrder, SignalKind};
use can_protocol::frame::{CanFrame, CanId};
use can_protocol::Catalog;
use proptest::prelude::*;

/// Reference placement of `size` raw bits at DBC `start` in `data`, one bit at a time.
fn reference_put(data: &mut [u8], start: u32, size: u32, order: BitOrder, raw: u64) {
    let mut pos = start;
    for k in 0..size {
        // Intel: value bit k (from LSB) goes to frame bit start + k.
        // Motorola: value bit (size-1-k) (from MSB) goes to the k-th position of the sawtooth.
        let (bit_of_value, frame_bit) = match order {
            BitOrder::LittleEndian => (k, start + k),
            BitOrder::BigEndian => {
                let b = pos;
                pos = if pos.is_multiple_of(8) {
                    pos + 15
                } else {
                    pos - 1
                };
                (size - 1 - k, b)
            }
        };
        let v = (raw >> bit_of_value) & 1;
        let (byte, bit) = ((frame_bit / 8) as usize, frame_bit % 8);
        data[byte] = (data[byte] & !(1 << bit)) | ((v as u8) << bit);
    }
}

/// A random signal layout that fits in `len` bytes: (start, size, order, signed).
fn layout(len: u32) -> impl Strategy<Value = (u32, u32, BitOrder, bool)> {
    (1u32..=64, any::<bool>(), any::<bool>()).prop_flat_map(move |(size, moto, signed)| {
        let size = size.min(len * 8);
        let order = if moto {
            BitOrder::BigEndian
        } else {
            BitOrder::LittleEndian
        };
        let starts: Vec<u32> = (0..len * 8)
            .filter(|&s| match order {
                BitOrder::LittleEndian => s + size <= len * 8,
                BitOrder::BigEndian => {
                    let msb = (s / 8) * 8 + (7 - s % 8);
                    msb + size <= len * 8
                }
            })
            .collect();
        (
            proptest::sample::select(starts),
            Just(size),
            Just(order),
            Just(signed && size >= 2),
        )
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: can_protocol::shell::fuzz_cases(), .. ProptestConfig::default() })]

    /// decode(encode(x)) = x within one LSB, for every signal of the bench catalog at once.
    #[test]
    fn catalog_roundtrip_within_one_lsb(seed in proptest::collection::vec(0.0f64..=1.0, 32)) {
        for m in Catalog::amb().messages() {
            let values: Vec<f64> = m.signals.iter().enumerate().map(|(i, s)| {
                let u = seed[i % seed.len()];
                let v = s.min + u * (s.max - s.min);
                if matches!(s.kind, SignalKind::Float32 | SignalKind::Float64) { v.clamp(-1e30, 1e30) } else { v }
            }).collect();
            let f = m.encode(&values).unwrap();
            let back = m.decode(&f).unwrap();
            for ((s, v), b) in m.signals.iter().zip(&values).zip(&back) {
                // Integer signals: half an LSB, plus the rounding of the decode's own float
                // arithmetic (a few ulps of the value: an exact half-LSB value such as
                // ToolY = 1.9845120755 m lands 1e-19 m past the half LSB, which a slack relative to
                // the LSB missed — found by the 10⁶-case run).
                let tol = match s.kind {
                    SignalKind::Float32 => v.abs() * 1e-7,
                    SignalKind::Float64 => 0.0,
                    _ => s.factor.abs() * 0.5 + 4.0 * f64::EPSILON * v.abs().max(s.offset.abs()),
                };
                prop_assert!((v - b).abs() <= tol, "{}.{}: {} -> {}", m.name, s.name, v, b);
            }
        }
    }

    /// Random layouts in Intel and Motorola order agree with the bit-by-bit reference, in
    /// classic messages of 1 to 8 bytes and in CAN FD messages of every FD length up to 64
    /// (`VFrameFormat` StandardCAN_FD), where the sawtooth runs over 64 bytes and signals can
    /// sit past byte 8. Messages shorter than 8 bytes and signals spread over 9 bytes take the
    /// codec's byte loop, the others its 8-byte window, which for a signal in the last 8 bytes
    /// ends with the message.
    #[test]
    fn layouts_match_reference((fd, len, (start, size, order, signed)) in (proptest::sample::select(vec![1u32, 2, 3, 5, 7, 8, 12, 16, 20, 24, 32, 48, 64]), any::<bool>()).prop_flat_map(|(len, fd)| (Just(len > 8 || fd), Just(len as usize), layout(len))), raw in any::<u64>(), noise in proptest::collection::vec(any::<u8>(), 64)) {
        let o = if order == BitOrder::BigEndian { 0 } else { 1 };
        let sg = if signed { '-' } else { '+' };
        // The attribute definition as amb.dbc has it; value 14 is StandardCAN_FD.
        let fd_attr = if fd {
            concat!(
                "BA_DEF_ BO_ \"VFrameFormat\" ENUM \"StandardCAN\",\"ExtendedCAN\",\"reserved\",",
                "\"J1939PG\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",",
                "\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",",
                "\"StandardCAN_FD\",\"ExtendedCAN_FD\";\n",
                "BA_DEF_DEF_ \"VFrameFormat\" \"StandardCAN\";\n",
                "BA_ \"VFrameFormat\" BO_ 1 14;\n",
            )
        } else {
            ""
        };
        let dbc = format!("VERSION \"\"\nNS_ :\nBS_:\nBU_: A\nBO_ 1 M: {len} A\n SG_ s : {start}|{size}@{o}{sg} (1,0) [0|0] \"\" A\n{fd_attr}");
        let cat = Catalog::from_dbc_str(&dbc, "p.dbc").unwrap();
        let m = cat.message("M").unwrap();
        prop_assert_eq!((m.fd, m.len), (fd, len));
        let s = &m.signals[0];
        let unmasked = raw;
        let raw = if size == 64 { raw } else { raw & ((1u64 << size) - 1) };
        let mut want = noise[..len].to_vec();
        reference_put(&mut want, start, size, order, raw);
        // Decode the reference bytes: the raw bits must come back, neighbours untouched.
        prop_assert_eq!(s.raw_bits(&want), raw);
        // Encode into the same noise: must produce exactly the reference bytes (the bits above
        // `size` of what is encoded are dropped, not spilled into the neighbours).
        let mut got = noise[..len].to_vec();
        s.encode_raw(&mut got, unmasked);
        prop_assert_eq!(&got, &want);
        // Through a frame of the message's format the physical value (factor 1, offset 0) is
        // the raw value, sign-extended from `size` bits when signed; the other format is
        // refused.
        let id = CanId::Standard(1);
        let (frame, other) = if fd {
            (CanFrame::fd(id, &want, true).unwrap(), CanFrame::classic(id, &want[..len.min(8)]).unwrap())
        } else {
            (CanFrame::classic(id, &want).unwrap(), CanFrame::fd(id, &want, true).unwrap())
        };
        let value = if signed && (raw >> (size - 1)) & 1 == 1 {
            (i128::from(raw) - (1i128 << size)) as f64
        } else {
            raw as f64
        };
        prop_assert_eq!(m.decode(&frame).unwrap()[0], value);
        prop_assert!(m.decode(&other).is_err());
    }

    /// Arbitrary frames never panic the decoder; they decode or give a typed error.
    #[test]
    fn arbitrary_frames_never_panic(id in proptest::sample::select(Catalog::amb().messages().iter().map(|m| m.id.raw() as u16).collect::<Vec<_>>()), fd in any::<bool>(), bytes in proptest::collection::vec(any::<u8>(), 0..=64)) {
        let f = if fd {
            let n = [0usize, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64].into_iter().filter(|&l| l <= bytes.len()).max().unwrap_or(0);
            CanFrame::fd(CanId::Standard(id), &bytes[..n], true).unwrap()
        } else {
            CanFrame::classic(CanId::Standard(id), &bytes[..bytes.len().min(8)]).unwrap()
        };
        let _ = Catalog::amb().decode(&f);
        let _ = can_protocol::bench::decode_named(Catalog::amb(), &f);
        for p in [can_protocol::Profile::Classic, can_protocol::Profile::Fd] {
            let c = can_protocol::ProfileCodec::new(Catalog::amb(), p).unwrap();
            let _ = c.decode(&f, &mut Default::default(), &mut Default::default());
        }
    }

    /// Arbitrary kernel buffers and log lines never panic their parsers.
    #[test]
    fn arbitrary_input_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..100), line in ".{0,80}") {
        let _ = CanFrame::from_kernel_bytes(&bytes);
        let _ = parse_line(&line);
        let _ = parse_line(&format!("(1.000000) x {line}"));
    }

    /// A corrupted DBC (one byte changed) is a parse result or an error, never a panic.
    #[test]
    fn mutated_dbc_never_panics(pos in 0usize..can_protocol::dbc::AMB_DBC.len(), b in 32u8..127) {
        let mut t = can_protocol::dbc::AMB_DBC.as_bytes().to_vec();
        t[pos] = b;
        let text = String::from_utf8_lossy(&t);
        if let Err(e) = Catalog::from_dbc_str(&text, "m.dbc") {
            prop_assert!(e.to_string().starts_with("m.dbc"));
        }
    }
}
