//! The bench bus for programs in other languages: a C ABI over [`can_protocol::Bus`], so a
//! controller in Python (the python-can interface in `python/`), C or anything with a
//! foreign-function interface joins every bus the bench speaks, `local:` shared memory
//! included, with the transport's own code. Frames cross the ABI in the kernel's layout
//! (`struct can_frame`, 16 bytes; `struct canfd_frame`, 72 bytes), as on a SocketCAN socket.
//! `include/amb_bus.h` declares the functions.

use can_protocol::frame::{KernelFrame, CANFD_MTU, CAN_MTU};
use can_protocol::{Bus, BusItem, BusOptions, BusSpec, CanFrame};
use std::cell::RefCell;
use std::ffi::{c_char, c_int, CStr, CString};
use std::time::Duration;

/// A joined bus and the runtime its transport runs on (one thread: the caller's).
pub struct AmbBus {
    bus: Bus,
    rt: tokio::runtime::Runtime,
}

thread_local! {
    /// The last error of this thread, for `amb_bus_last_error`.
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_error(msg: impl std::fmt::Display) {
    let text = msg.to_string().replace('\0', " ");
    LAST_ERROR.with(|e| *e.borrow_mut() = CString::new(text).unwrap_or_default());
}

/// Join the bus named by a bus string (`local:NAME`, `local-sock:NAME`, `socketcan:IFACE`).
/// `spin_us`: on `local:`, how long a receive polls before it sleeps (0: sleep at once; a
/// lockstep controller answers faster with about 200). Returns NULL on error
/// (`amb_bus_last_error` says why).
///
/// # Safety
/// `spec` is a NUL-terminated string.
#[no_mangle]
pub unsafe extern "C" fn amb_bus_open(spec: *const c_char, spin_us: u32) -> *mut AmbBus {
    if spec.is_null() {
        set_error("amb_bus_open: spec is NULL");
        return std::ptr::null_mut();
    }
    // SAFETY: the caller passes a NUL-terminated string.
    let spec = unsafe { CStr::from_ptr(spec) }
        .to_string_lossy()
        .into_owned();
    match open(&spec, spin_us) {
        Ok(b) => Box::into_raw(Box::new(b)),
        Err(e) => {
            set_error(e);
            std::ptr::null_mut()
        }
    }
}

fn open(spec: &str, spin_us: u32) -> Result<AmbBus, String> {
    let spec: BusSpec = spec.parse().map_err(|e| format!("{e}"))?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("starting the bus runtime: {e}"))?;
    let opts = BusOptions {
        // A spin longer than 10 ms would outlast the receive timeouts it is meant for.
        spin: Duration::from_micros(u64::from(spin_us.min(10_000))),
        ..BusOptions::default()
    };
    let bus = rt
        .block_on(Bus::open(&spec, opts))
        .map_err(|e| format!("joining {spec}: {e}"))?;
    Ok(AmbBus { bus, rt })
}

/// Leave the bus and free the handle (NULL is ignored).
///
/// # Safety
/// `bus` is NULL or a handle from `amb_bus_open` not closed yet.
#[no_mangle]
pub unsafe extern "C" fn amb_bus_close(bus: *mut AmbBus) {
    if !bus.is_null() {
        // SAFETY: the caller passes a handle of amb_bus_open, closed once.
        drop(unsafe { Box::from_raw(bus) });
    }
}

/// Decode `n` frames of kernel layout laid one after the other, each `CAN_MTU` (16) or
/// `CANFD_MTU` (72) bytes as its own FD flag says.
fn frames_from(bytes: &[u8], n: usize) -> Result<Vec<CanFrame>, String> {
    // No more frames than the buffer can hold, whatever `n` claims.
    let mut out = Vec::with_capacity(n.min(bytes.len() / CAN_MTU));
    let mut at = 0;
    for k in 0..n {
        // A canfd_frame says so in its flags byte (CANFD_FDF, bit 2) — as the kernel reads
        // a buffer whose length it is told, the length decides: 72 bytes when the flag is set.
        let fdf = bytes.get(at + 5).is_some_and(|f| f & 0x04 != 0);
        let len = if fdf { CANFD_MTU } else { CAN_MTU };
        let b = bytes
            .get(at..at + len)
            .ok_or_else(|| format!("frame {k}: buffer ends after {} bytes", bytes.len()))?;
        match CanFrame::from_kernel_bytes(b) {
            Ok(KernelFrame::Data(f)) => out.push(f),
            Ok(KernelFrame::Error { .. }) => return Err(format!("frame {k}: an error frame")),
            Err(e) => return Err(format!("frame {k}: {e}")),
        }
        at += len;
    }
    Ok(out)
}

/// Send frames as one batch (on `local:` a reader sees all of them or none): `n` frames in
/// kernel layout one after the other in `frames`, `len` bytes in all. An FD frame has
/// `CANFD_FDF` (0x04) set in its flags byte and takes 72 bytes; a classic frame 16. Returns
/// 0, or -1 on error.
///
/// # Safety
/// `bus` is a live handle; `frames` points to `len` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn amb_bus_send(
    bus: *mut AmbBus,
    frames: *const u8,
    len: usize,
    n: usize,
) -> c_int {
    // SAFETY: the caller passes a live handle.
    let Some(b) = (unsafe { bus.as_mut() }) else {
        set_error("amb_bus_send: bus is NULL");
        return -1;
    };
    if frames.is_null() {
        set_error("amb_bus_send: frames is NULL");
        return -1;
    }
    // SAFETY: the caller passes `len` readable bytes.
    let bytes = unsafe { std::slice::from_raw_parts(frames, len) };
    let fs = match frames_from(bytes, n) {
        Ok(f) => f,
        Err(e) => {
            set_error(format!("amb_bus_send: {e}"));
            return -1;
        }
    };
    match b.rt.block_on(b.bus.send_all(&fs)) {
        Ok(()) => 0,
        Err(e) => {
            set_error(e);
            -1
        }
    }
}

/// Receive one frame into `out` (72 bytes of room), waiting up to `timeout_us` µs (negative:
/// forever; 0: only what is queued). Returns the bytes written (16 for a classic frame, 72
/// for FD), 0 when nothing came in time, or -1 on error. `timestamp_ns`, when not NULL,
/// gets the frame's bus time (ns since the Unix epoch). Bus events (error frames, missed
/// frames) are skipped; `amb_bus_missed` counts the frames this node missed.
///
/// # Safety
/// `bus` is a live handle; `out` points to 72 writable bytes; `timestamp_ns` is NULL or
/// writable.
#[no_mangle]
pub unsafe extern "C" fn amb_bus_recv(
    bus: *mut AmbBus,
    out: *mut u8,
    timeout_us: i64,
    timestamp_ns: *mut u64,
) -> c_int {
    // SAFETY: the caller passes a live handle.
    let Some(b) = (unsafe { bus.as_mut() }) else {
        set_error("amb_bus_recv: bus is NULL");
        return -1;
    };
    if out.is_null() {
        set_error("amb_bus_recv: out is NULL");
        return -1;
    }
    let got = match recv(b, timeout_us) {
        Ok(Some(r)) => r,
        Ok(None) => return 0,
        Err(e) => {
            set_error(e);
            return -1;
        }
    };
    let mut buf = [0u8; CANFD_MTU];
    let n = got.frame.to_kernel_bytes(&mut buf);
    // SAFETY: the caller passes 72 writable bytes; n ≤ 72.
    unsafe { std::ptr::copy_nonoverlapping(buf.as_ptr(), out, n) };
    if !timestamp_ns.is_null() {
        // SAFETY: the caller passes NULL or a writable u64.
        unsafe { *timestamp_ns = got.timestamp_ns };
    }
    n as c_int
}

fn recv(b: &mut AmbBus, timeout_us: i64) -> Result<Option<can_protocol::Received>, String> {
    let deadline = (timeout_us >= 0)
        .then(|| std::time::Instant::now() + Duration::from_micros(timeout_us as u64));
    loop {
        let item = match deadline {
            None => Some(b.rt.block_on(b.bus.recv())),
            Some(d) => {
                let left = d.saturating_duration_since(std::time::Instant::now());
                if left.is_zero() {
                    b.bus.try_recv().transpose()
                } else {
                    b.rt.block_on(async { tokio::time::timeout(left, b.bus.recv()).await.ok() })
                }
            }
        };
        match item {
            None => return Ok(None),
            Some(Err(e)) => return Err(e.to_string()),
            Some(Ok(BusItem::Frame(r))) => return Ok(Some(r)),
            // Events are not frames; look again (within the same deadline).
            Some(Ok(BusItem::Event(_))) => {
                if deadline.is_some_and(|d| std::time::Instant::now() >= d) {
                    return Ok(None);
                }
            }
        }
    }
}

/// Frames this node missed (sequence gaps on `local:`/`local-sock:`), or 0 for NULL.
///
/// # Safety
/// `bus` is NULL or a live handle.
#[no_mangle]
pub unsafe extern "C" fn amb_bus_missed(bus: *const AmbBus) -> u64 {
    // SAFETY: the caller passes NULL or a live handle.
    unsafe { bus.as_ref() }.map_or(0, |b| b.bus.stats().rx_missed)
}

/// The last error of the calling thread, as text (valid until its next call that fails).
#[no_mangle]
pub extern "C" fn amb_bus_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_handles_exchange_classic_and_fd_frames_in_kernel_layout() {
        let name = format!("local:ffi-test-{}", std::process::id());
        let spec = CString::new(name).unwrap();
        // SAFETY: valid strings and buffers throughout.
        unsafe {
            let a = amb_bus_open(spec.as_ptr(), 0);
            let b = amb_bus_open(spec.as_ptr(), 0);
            assert!(!a.is_null() && !b.is_null());
            // A classic frame 0x123 [1 2 3] and an FD frame 0x456 with BRS, 12 bytes, laid
            // out by hand as <linux/can.h> defines the structs.
            let mut bytes = [0u8; 16 + 72];
            bytes[0..4].copy_from_slice(&0x123u32.to_ne_bytes());
            bytes[4] = 3;
            bytes[8..11].copy_from_slice(&[1, 2, 3]);
            bytes[16..20].copy_from_slice(&0x456u32.to_ne_bytes());
            bytes[20] = 12;
            bytes[21] = 0x04 | 0x01; // CANFD_FDF | CANFD_BRS
            for k in 0..12 {
                bytes[24 + k] = k as u8;
            }
            assert_eq!(amb_bus_send(a, bytes.as_ptr(), bytes.len(), 2), 0);
            let mut out = [0u8; 72];
            let mut ts = 0u64;
            assert_eq!(amb_bus_recv(b, out.as_mut_ptr(), 2_000_000, &mut ts), 16);
            assert_eq!(&out[..16], &bytes[..16]);
            assert!(ts > 0);
            assert_eq!(
                amb_bus_recv(b, out.as_mut_ptr(), 2_000_000, std::ptr::null_mut()),
                72
            );
            assert_eq!(&out[..], &bytes[16..]);
            // Nothing more: a zero timeout returns 0 at once.
            assert_eq!(
                amb_bus_recv(b, out.as_mut_ptr(), 0, std::ptr::null_mut()),
                0
            );
            amb_bus_close(a);
            amb_bus_close(b);
        }
    }

    #[test]
    fn errors_are_named() {
        let bad = CString::new("can0").unwrap();
        // SAFETY: valid strings; a NULL handle is allowed.
        unsafe {
            assert!(amb_bus_open(bad.as_ptr(), 0).is_null());
            let msg = CStr::from_ptr(amb_bus_last_error()).to_string_lossy();
            assert!(msg.contains("can0"), "{msg}");
            let f = [0u8; 16];
            assert_eq!(amb_bus_send(std::ptr::null_mut(), f.as_ptr(), 16, 1), -1);
            let msg = CStr::from_ptr(amb_bus_last_error()).to_string_lossy();
            assert!(msg.contains("NULL"), "{msg}");
        }
    }
}
