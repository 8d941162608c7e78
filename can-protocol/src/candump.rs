//! The can-utils log format (`candump -L`, read by `canplayer` and `log2asc`):
//!
//! ```text
//! (1436509052.249713) vcan0 123#DEADBEEF        classic data frame
//! (1436509052.249713) vcan0 1F334455#1122       29-bit id (8 hex digits)
//! (1436509052.249713) vcan0 123#R               remote frame (123#R4: with DLC 4)
//! (1436509052.249713) vcan0 123##5112233        CAN FD, flags nibble (BRS=1, ESI=2, FDF=4)
//! (1436509052.249713) vcan0 20000080#0000000000000000   error frame (CAN_ERR_FLAG in id)
//! ```

use std::io::{BufRead, Write};

use thiserror::Error;

use crate::frame::{CanFrame, CanId, KernelFrame, CANFD_BRS, CANFD_ESI, CANFD_FDF};

const CAN_ERR_FLAG: u32 = 0x2000_0000;

/// One line of a candump log.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LogRecord {
    /// Receive time, microseconds since the Unix epoch.
    pub timestamp_us: u64,
    /// Interface name as written in the log (`vcan0`, `can0`, or a `local:` bus name).
    pub iface: String,
    /// The frame: data/remote, or an error frame.
    pub frame: KernelFrame,
}

/// A candump log that cannot be read.
#[derive(Debug, Error)]
pub enum CandumpError {
    /// A malformed line.
    #[error("{source_name}:{line}: {error}")]
    Parse {
        /// File name or label.
        source_name: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong (in the message, so not also a source: it would print twice).
        error: LineError,
    },
    /// An I/O error.
    #[error("{source_name}: {err}")]
    Io {
        /// File name or label.
        source_name: String,
        /// The I/O error.
        err: std::io::Error,
    },
}

/// What is wrong with a candump line (or with a frame in `cansend` syntax).
#[derive(Clone, Debug, Error, PartialEq)]
pub enum LineError {
    /// Longer than [`MAX_LINE`] (e.g. `/dev/zero`).
    #[error("line longer than {MAX_LINE} bytes: not a candump log")]
    TooLong,
    /// Bytes that are not UTF-8.
    #[error("not UTF-8 text: not a candump log")]
    NotText,
    /// No `(` at the start.
    #[error("line does not start with '(timestamp)'")]
    NoTimestamp,
    /// No `)` closing the timestamp.
    #[error("no ')' after the timestamp")]
    UnclosedTimestamp,
    /// A timestamp that is not `SECONDS.MICROSECONDS` with six digits after the point.
    #[error("timestamp '{0}': {1}")]
    BadTimestamp(String, &'static str),
    /// Nothing after the timestamp.
    #[error("no interface name")]
    NoInterface,
    /// Nothing after the interface.
    #[error("no frame")]
    NoFrame,
    /// A frame without `#` between id and data.
    #[error("no '#' in frame '{0}'")]
    NoHash(String),
    /// An id that is not hexadecimal.
    #[error("bad CAN id '{0}'")]
    BadId(String),
    /// An id of neither 3 nor 8 hex digits.
    #[error("CAN id '{0}' has {1} digits (3 for 11-bit, 8 for 29-bit)")]
    IdDigits(String, usize),
    /// An error frame whose data is not 8 bytes.
    #[error("error frame with {0} data bytes (expected 8)")]
    ErrorFrameLength(usize),
    /// A CAN FD frame whose flags nibble is missing, not hexadecimal or unknown.
    #[error("bad CAN FD flags nibble in '{0}'")]
    FdFlags(String),
    /// Data that are not pairs of hex digits.
    #[error("bad data '{0}': {1}")]
    BadData(String, &'static str),
    /// A remote frame's DLC that is not hexadecimal.
    #[error("bad remote DLC '{0}'")]
    BadDlc(String),
    /// An id, length or DLC the frame cannot have.
    #[error(transparent)]
    Frame(#[from] crate::error::FrameError),
}

/// Upper-case hex digits.
const HEX: &[u8; 16] = b"0123456789ABCDEF";

/// Bytes in upper-case hex, two digits each.
fn hex_upper(out: &mut String, bytes: &[u8]) {
    // Digits into a buffer, then one append, not a push per digit (a capacity check and a
    // char encoding each): a 64-byte FD frame's line formats in 64 ns instead of 90.
    let mut buf = [0u8; 2 * 64];
    for chunk in bytes.chunks(64) {
        for (d, &b) in buf.chunks_exact_mut(2).zip(chunk) {
            d[0] = HEX[usize::from(b >> 4)];
            d[1] = HEX[usize::from(b & 15)];
        }
        out.push_str(std::str::from_utf8(&buf[..2 * chunk.len()]).expect("hex digits are ASCII"));
    }
}

/// `v` in upper-case hex, zero-padded to at least `digits` digits.
fn hex_digits(out: &mut String, v: u32, digits: usize) {
    let needed = (32 - v.leading_zeros() as usize).div_ceil(4);
    for k in (0..digits.max(needed)).rev() {
        out.push(HEX[(v.checked_shr(4 * k as u32).unwrap_or(0) & 15) as usize] as char);
    }
}

/// `v` in decimal, zero-padded to at least `width` digits.
fn decimal(out: &mut String, v: u64, width: usize) {
    let mut buf = [0u8; 20];
    let (mut n, mut k) = (v, buf.len());
    loop {
        k -= 1;
        buf[k] = b'0' + (n % 10) as u8;
        n /= 10;
        if n == 0 && buf.len() - k >= width {
            break;
        }
    }
    out.push_str(std::str::from_utf8(&buf[k..]).expect("decimal digits are ASCII"));
}

/// Append the frame part of a log line to `s` (see [`format_frame`]).
fn push_frame(s: &mut String, frame: &CanFrame) {
    hex_digits(s, frame.id().raw(), frame.id().hex_width());
    if frame.is_fd() {
        // Linux ≥ 6.0 sets CANFD_FDF on every FD frame and candump prints it; so do we.
        let mut flags = CANFD_FDF;
        if frame.brs() {
            flags |= CANFD_BRS;
        }
        if frame.esi() {
            flags |= CANFD_ESI;
        }
        s.push_str("##");
        hex_digits(s, u32::from(flags), 1);
        hex_upper(s, frame.data());
    } else if frame.is_remote() {
        s.push_str("#R");
        if !frame.is_empty() {
            hex_digits(s, frame.len() as u32, 1);
        }
    } else {
        s.push('#');
        hex_upper(s, frame.data());
    }
}

/// The frame part of a log line (`123#DEADBEEF`, `123##1AA`, …), as can-utils prints it.
pub fn format_frame(frame: &CanFrame) -> String {
    let mut s = String::with_capacity(16 + 2 * frame.len());
    push_frame(&mut s, frame);
    s
}

/// Append one log line, without its newline, to `s` (see [`format_record`]).
fn push_record(s: &mut String, timestamp_us: u64, iface: &str, frame: &KernelFrame) {
    s.push('(');
    decimal(s, timestamp_us / 1_000_000, 1);
    s.push('.');
    decimal(s, timestamp_us % 1_000_000, 6);
    s.push_str(") ");
    s.push_str(iface);
    s.push(' ');
    match frame {
        KernelFrame::Data(f) => push_frame(s, f),
        KernelFrame::Error { class, data } => {
            hex_digits(s, class | CAN_ERR_FLAG, 8);
            s.push('#');
            hex_upper(s, data);
        }
    }
}

/// A log line as candump -L writes it: `(seconds.micros) iface frame`.
pub fn format_record(rec: &LogRecord) -> String {
    let mut s = String::with_capacity(48 + 2 * 64);
    push_record(&mut s, rec.timestamp_us, &rec.iface, &rec.frame);
    s
}

fn parse_hex_bytes(s: &str) -> Result<Vec<u8>, LineError> {
    // can-utils accepts '.' separators between bytes in cansend syntax; logs have none.
    let digits: Vec<u8> = s.bytes().filter(|&c| c != b'.').collect();
    if !digits.len().is_multiple_of(2) {
        return Err(LineError::BadData(s.into(), "an odd number of hex digits"));
    }
    digits
        .chunks(2)
        .map(|p| {
            std::str::from_utf8(p)
                .ok()
                .and_then(|t| u8::from_str_radix(t, 16).ok())
                .ok_or_else(|| LineError::BadData(s.into(), "not hexadecimal"))
        })
        .collect()
}

/// Parse the frame part of a log line (also the `cansend` syntax).
pub fn parse_frame(s: &str) -> Result<KernelFrame, LineError> {
    let hash = s.find('#').ok_or_else(|| LineError::NoHash(s.into()))?;
    let (id_s, rest) = (&s[..hash], &s[hash + 1..]);
    let id_v = u32::from_str_radix(id_s, 16).map_err(|_| LineError::BadId(id_s.into()))?;
    let id = match id_s.len() {
        3 => CanId::standard(id_v as u16)?,
        8 => {
            if id_v & CAN_ERR_FLAG != 0 {
                let data = parse_hex_bytes(rest)?;
                if data.len() != 8 {
                    return Err(LineError::ErrorFrameLength(data.len()));
                }
                let mut d = [0u8; 8];
                d.copy_from_slice(&data);
                return Ok(KernelFrame::Error {
                    class: id_v & !CAN_ERR_FLAG & 0x1FFF_FFFF,
                    data: d,
                });
            }
            CanId::extended(id_v)?
        }
        n => return Err(LineError::IdDigits(id_s.into(), n)),
    };
    if let Some(fd) = rest.strip_prefix('#') {
        let mut chars = fd.chars();
        let flags = chars
            .next()
            .and_then(|c| c.to_digit(16))
            .map(|d| d as u8)
            .filter(|f| f & !(CANFD_BRS | CANFD_ESI | CANFD_FDF) == 0)
            .ok_or_else(|| LineError::FdFlags(s.into()))?;
        let data = parse_hex_bytes(chars.as_str())?;
        let mut f = CanFrame::fd(id, &data, flags & CANFD_BRS != 0)?;
        f.set_esi(flags & CANFD_ESI != 0);
        return Ok(KernelFrame::Data(f));
    }
    if let Some(r) = rest.strip_prefix('R').or_else(|| rest.strip_prefix('r')) {
        let dlc = if r.is_empty() {
            0
        } else {
            u8::from_str_radix(r, 16).map_err(|_| LineError::BadDlc(r.into()))?
        };
        return Ok(KernelFrame::Data(CanFrame::remote(id, dlc)?));
    }
    // Classic data; an optional "_<dlc>" suffix (len8_dlc) is accepted and ignored.
    let data_s = rest.split('_').next().unwrap_or("");
    let data = parse_hex_bytes(data_s)?;
    Ok(KernelFrame::Data(CanFrame::classic(id, &data)?))
}

/// Parse one log line.
pub fn parse_line(line: &str) -> Result<LogRecord, LineError> {
    let line = line.trim();
    let rest = line.strip_prefix('(').ok_or(LineError::NoTimestamp)?;
    let close = rest.find(')').ok_or(LineError::UnclosedTimestamp)?;
    let ts = &rest[..close];
    let bad = |why| LineError::BadTimestamp(ts.into(), why);
    let (sec, usec) = ts.split_once('.').ok_or(bad("no '.'"))?;
    if usec.len() != 6 {
        return Err(bad("must have 6 digits after the point"));
    }
    let sec: u64 = sec.parse().map_err(|_| bad("bad seconds"))?;
    let usec: u64 = usec.parse().map_err(|_| bad("bad microseconds"))?;
    let mut fields = rest[close + 1..].split_whitespace();
    let iface = fields.next().ok_or(LineError::NoInterface)?.to_string();
    let frame_s = fields.next().ok_or(LineError::NoFrame)?;
    // Anything after the frame (e.g. " T"/" R" direction marks) is ignored.
    let frame = parse_frame(frame_s)?;
    Ok(LogRecord {
        timestamp_us: sec * 1_000_000 + usec,
        iface,
        frame,
    })
}

/// The longest line a candump log can hold with room to spare: a 64-byte FD frame is
/// about 170 characters; a longer line is not a candump line (e.g. `/dev/zero`).
pub const MAX_LINE: usize = 4096;

/// Records of a log, one line at a time (nothing is held but the current line): a malformed
/// or over-long line is an error that names it, and ends the reading.
pub struct LogReader<R: BufRead> {
    reader: R,
    source_name: String,
    line: usize,
    buf: Vec<u8>,
    done: bool,
}

impl<R: BufRead> LogReader<R> {
    /// Read `reader`, naming it `source_name` in errors.
    pub fn new(reader: R, source_name: &str) -> Self {
        LogReader {
            reader,
            source_name: source_name.to_string(),
            line: 0,
            buf: Vec::new(),
            done: false,
        }
    }

    fn fail(&mut self, error: LineError) -> Option<Result<LogRecord, CandumpError>> {
        self.done = true;
        Some(Err(CandumpError::Parse {
            source_name: self.source_name.clone(),
            line: self.line,
            error,
        }))
    }
}

impl<R: BufRead> Iterator for LogReader<R> {
    type Item = Result<LogRecord, CandumpError>;

    fn next(&mut self) -> Option<Self::Item> {
        use std::io::Read;
        while !self.done {
            self.buf.clear();
            self.line += 1;
            // One byte more than allowed: a line that fills it is too long.
            let limit = (MAX_LINE + 1) as u64;
            let n = match (&mut self.reader)
                .take(limit)
                .read_until(b'\n', &mut self.buf)
            {
                Ok(n) => n,
                Err(err) => {
                    self.done = true;
                    return Some(Err(CandumpError::Io {
                        source_name: self.source_name.clone(),
                        err,
                    }));
                }
            };
            if n == 0 {
                return None;
            }
            if self.buf.len() > MAX_LINE && self.buf.last() != Some(&b'\n') {
                return self.fail(LineError::TooLong);
            }
            let Ok(text) = std::str::from_utf8(&self.buf) else {
                return self.fail(LineError::NotText);
            };
            let text = text.trim();
            // Empty lines and comments (`# …`, which canplayer skips too, and `amb-can dump`
            // writes where it missed frames).
            if text.is_empty() || text.starts_with('#') {
                continue;
            }
            return Some(match parse_line(text) {
                Ok(rec) => Ok(rec),
                Err(e) => return self.fail(e),
            });
        }
        None
    }
}

/// Read a whole log; an error names the line.
pub fn read_log<R: BufRead>(reader: R, source_name: &str) -> Result<Vec<LogRecord>, CandumpError> {
    LogReader::new(reader, source_name).collect()
}

/// Streaming writer of a candump log.
pub struct LogWriter<W: Write> {
    out: W,
    /// Lines written.
    pub lines: u64,
    /// The line being written (its memory reused line after line).
    line: String,
}

impl<W: Write> LogWriter<W> {
    /// Wrap a writer.
    pub fn new(out: W) -> Self {
        LogWriter {
            out,
            lines: 0,
            line: String::with_capacity(256),
        }
    }

    /// Append one line, at `timestamp_us` on `iface`.
    fn line(&mut self, timestamp_us: u64, iface: &str, frame: &KernelFrame) -> std::io::Result<()> {
        self.line.clear();
        push_record(&mut self.line, timestamp_us, iface, frame);
        self.line.push('\n');
        self.out.write_all(self.line.as_bytes())?;
        self.lines += 1;
        Ok(())
    }

    /// Append one record.
    pub fn write(&mut self, rec: &LogRecord) -> std::io::Result<()> {
        self.line(rec.timestamp_us, &rec.iface, &rec.frame)
    }

    /// Append a data frame with a timestamp in nanoseconds since the epoch.
    pub fn write_frame(
        &mut self,
        timestamp_ns: u64,
        iface: &str,
        frame: &CanFrame,
    ) -> std::io::Result<()> {
        self.line(timestamp_ns / 1000, iface, &KernelFrame::Data(*frame))
    }

    /// Flush the underlying writer.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }

    /// The underlying writer.
    pub fn into_inner(self) -> W {
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_like_can_utils() {
        let f = CanFrame::classic(CanId::Standard(0x123), &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap();
        let rec = LogRecord {
            timestamp_us: 1_436_509_052_249_713,
            iface: "vcan0".into(),
            frame: KernelFrame::Data(f),
        };
        assert_eq!(
            format_record(&rec),
            "(1436509052.249713) vcan0 123#DEADBEEF"
        );
        let g = CanFrame::fd(CanId::Extended(0x1F334455), &[0x11, 0x22, 0x33], true).unwrap();
        assert_eq!(format_frame(&g), "1F334455##5112233");
        let r = CanFrame::remote(CanId::Standard(0x7FF), 4).unwrap();
        assert_eq!(format_frame(&r), "7FF#R4");
    }

    #[test]
    fn fd_remote_error_roundtrip() {
        let lines = [
            "(0000000001.000001) vcan0 123##5112233",
            "(0000000001.000002) vcan0 1F334455##711223344556677881122334455667788",
            "(1.000003) can0 7FF#R",
            "(1.000004) can0 7FF#R4",
            "(1.000005) can0 20000080#0000000000000000",
            "(1.000006) can0 00000123#",
            "(1.000007) can0 123##4",
        ];
        for l in lines {
            let r = parse_line(l).unwrap_or_else(|e| panic!("{l}: {e}"));
            let back = format_record(&r);
            // Our writer prints the seconds without leading zeros, as candump does.
            let want = l.replacen("(0000000001", "(1", 1);
            assert_eq!(back, want);
        }
        let r = parse_line(lines[1]).unwrap();
        match r.frame {
            KernelFrame::Data(f) => {
                assert!(f.is_fd() && f.brs() && f.esi());
                assert_eq!(f.len(), 16);
                assert_eq!(f.id(), CanId::Extended(0x1F334455));
            }
            _ => panic!(),
        }
    }

    #[test]
    fn the_reader_streams_and_refuses_what_is_not_a_log() {
        use std::io::Read;
        // An endless stream of zero bytes (what `/dev/zero` gives): refused at its first line
        // after at most MAX_LINE + 1 bytes, not read into memory until it runs out.
        let mut r = LogReader::new(std::io::BufReader::new(std::io::repeat(0)), "/dev/zero");
        let e = r.next().unwrap().unwrap_err().to_string();
        assert!(
            e.starts_with("/dev/zero:1:") && e.contains("longer than 4096"),
            "{e}"
        );
        assert!(r.next().is_none(), "reading ends at the error");
        // Lines of any number, CRLF and blank lines included, one at a time.
        let log = "(1.000001) vcan0 123#00\r\n\n(1.000002) vcan0 124#01\n(1.000003) vcan0 125#";
        let recs: Vec<_> = LogReader::new(log.as_bytes(), "x")
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(recs.len(), 3);
        assert_eq!(recs[2].timestamp_us, 1_000_003);
        // A line of exactly MAX_LINE bytes is not refused for its length (and its trailing
        // field is ignored, as candump's direction marks are).
        let long = format!("(1.000001) vcan0 123#00 {}\n", "x".repeat(MAX_LINE - 25));
        assert_eq!(long.len(), MAX_LINE);
        assert!(LogReader::new(long.as_bytes(), "x").next().unwrap().is_ok());
        // Invalid UTF-8 is named, not a panic.
        let mut bin = Vec::new();
        std::io::repeat(0xFF)
            .take(10)
            .read_to_end(&mut bin)
            .unwrap();
        bin.push(b'\n');
        let e = LogReader::new(&bin[..], "b.log")
            .next()
            .unwrap()
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("b.log:1:") && e.contains("UTF-8"), "{e}");
    }

    #[test]
    fn reader_errors_name_the_line() {
        let log = "(1.000001) vcan0 123#00\n(1.000002) vcan0 123#0\n";
        let e = read_log(log.as_bytes(), "run.log").unwrap_err();
        assert!(e.to_string().starts_with("run.log:2:"), "{e}");
        for bad in [
            "1.0 vcan0 1#00",
            "(1.01) x 123#00",
            "(1.000001) x 12#00",
            "(1.000001) x 123##900",
            "(1.000001) x 123##1123",
            "(1.000001) x 123#001122334455667788",
            "(1.000001) x",
        ] {
            assert!(parse_line(bad).is_err(), "{bad}");
        }
    }
}
