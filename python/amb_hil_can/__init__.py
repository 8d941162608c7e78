"""python-can interface ``amb``: a python-can ``BusABC`` on the amb-hil bench buses.

``can.Bus(interface="amb", channel="local:NAME")`` joins the bench's shared-memory bus (or
``local-sock:NAME``, or ``socketcan:IFACE``) through ``libamb_bus.so``, the bench's own bus
code behind a C ABI (crate ``bus-ffi``). Frames cross it in the kernel's SocketCAN layout.

The library is looked up in ``$AMB_BUS_LIB`` (a file), then ``$AMB_HIL_LIB_DIR`` (set by
``hil`` for a controller it starts: the directory of its binaries), then the linker's path.
"""

import ctypes
import ctypes.util
import math
import os
import struct
import threading
import time

import can

__all__ = ["AmbBus", "load_library"]

_CAN_EFF_FLAG = 0x80000000
_CAN_RTR_FLAG = 0x40000000
_CAN_ERR_FLAG = 0x20000000
_CAN_EFF_MASK = 0x1FFFFFFF
_CAN_SFF_MASK = 0x7FF
_CANFD_BRS = 0x01
_CANFD_ESI = 0x02
_CANFD_FDF = 0x04
_CAN_MTU = 16
_CANFD_MTU = 72

_LIB = None


def load_library():
    """The loaded ``libamb_bus.so`` (loaded once), or ``can.CanInitializationError``."""
    global _LIB
    if _LIB is not None:
        return _LIB
    tried = []
    candidates = []
    if os.environ.get("AMB_BUS_LIB"):
        candidates.append(os.environ["AMB_BUS_LIB"])
    if os.environ.get("AMB_HIL_LIB_DIR"):
        candidates.append(os.path.join(os.environ["AMB_HIL_LIB_DIR"], "libamb_bus.so"))
    found = ctypes.util.find_library("amb_bus")
    if found:
        candidates.append(found)
    for path in candidates:
        try:
            lib = ctypes.CDLL(path)
        except OSError as e:
            tried.append(f"{path}: {e}")
            continue
        lib.amb_bus_open.restype = ctypes.c_void_p
        lib.amb_bus_open.argtypes = [ctypes.c_char_p, ctypes.c_uint32]
        lib.amb_bus_close.restype = None
        lib.amb_bus_close.argtypes = [ctypes.c_void_p]
        lib.amb_bus_send.restype = ctypes.c_int
        lib.amb_bus_send.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_size_t]
        lib.amb_bus_recv.restype = ctypes.c_int
        lib.amb_bus_recv.argtypes = [
            ctypes.c_void_p,
            ctypes.c_void_p,
            ctypes.c_int64,
            ctypes.POINTER(ctypes.c_uint64),
        ]
        lib.amb_bus_missed.restype = ctypes.c_uint64
        lib.amb_bus_missed.argtypes = [ctypes.c_void_p]
        lib.amb_bus_last_error.restype = ctypes.c_char_p
        lib.amb_bus_last_error.argtypes = []
        _LIB = lib
        return lib
    raise can.CanInitializationError(
        "libamb_bus.so not found: set AMB_BUS_LIB to the file or AMB_HIL_LIB_DIR to its "
        "directory (the workspace's target/debug after `cargo build`)"
        + ("; tried " + "; ".join(tried) if tried else "")
    )


def _error(lib):
    msg = lib.amb_bus_last_error()
    return msg.decode("utf-8", "replace") if msg else "unknown error"


def _encode(msg):
    """A python-can Message in the kernel's layout."""
    limit = _CAN_EFF_MASK if msg.is_extended_id else _CAN_SFF_MASK
    if not 0 <= msg.arbitration_id <= limit:
        kind = "extended" if msg.is_extended_id else "standard"
        raise can.CanOperationError(f"id 0x{msg.arbitration_id:X} does not fit a {kind} id")
    word = msg.arbitration_id
    if msg.is_extended_id:
        word |= _CAN_EFF_FLAG
    data = bytes(msg.data or b"")
    if msg.is_fd:
        if len(data) > 64:
            raise can.CanOperationError(f"FD frame 0x{msg.arbitration_id:X}: {len(data)} bytes > 64")
        flags = _CANFD_FDF
        if msg.bitrate_switch:
            flags |= _CANFD_BRS
        if msg.error_state_indicator:
            flags |= _CANFD_ESI
        return struct.pack("=IBBBB", word, len(data), flags, 0, 0) + data.ljust(64, b"\0")
    if msg.is_remote_frame:
        word |= _CAN_RTR_FLAG
        return struct.pack("=IBBBB", word, msg.dlc, 0, 0, 0) + b"\0" * 8
    if len(data) > 8:
        raise can.CanOperationError(f"classic frame 0x{msg.arbitration_id:X}: {len(data)} bytes > 8")
    return struct.pack("=IBBBB", word, len(data), 0, 0, 0) + data.ljust(8, b"\0")


def _decode(buf, n, ts_ns, channel):
    word, length, flags = struct.unpack_from("=IBB", buf, 0)
    ext = bool(word & _CAN_EFF_FLAG)
    arb = word & (_CAN_EFF_MASK if ext else _CAN_SFF_MASK)
    fd = n == _CANFD_MTU
    rtr = (not fd) and bool(word & _CAN_RTR_FLAG)
    data = b"" if rtr else bytes(buf[8 : 8 + length])
    return can.Message(
        timestamp=ts_ns / 1e9,
        arbitration_id=arb,
        is_extended_id=ext,
        is_remote_frame=rtr,
        is_error_frame=bool(word & _CAN_ERR_FLAG),
        is_fd=fd,
        bitrate_switch=fd and bool(flags & _CANFD_BRS),
        error_state_indicator=fd and bool(flags & _CANFD_ESI),
        dlc=length,
        data=data,
        channel=channel,
    )


class AmbBus(can.BusABC):
    """A python-can bus on an amb-hil bench bus.

    ``channel``: a bench bus string, ``local:NAME``, ``local-sock:NAME`` or ``socketcan:IFACE``.
    ``spin_us``: on ``local:``, how long a receive polls before it sleeps (a lockstep
    controller answers sooner with about 200; 0, the default, sleeps at once).
    ``fd`` is accepted for python-can's sake: the bench buses always carry both frame kinds.
    """

    # A receive waits in slices of this much, so that a send or shutdown from another thread
    # (python-can's Notifier and a sender) gets the handle between them.
    _SLICE_S = 0.01

    def __init__(self, channel, spin_us=0, fd=True, **kwargs):
        if not isinstance(channel, str) or not channel:
            raise can.CanInitializationError(
                f"amb: channel must be a bench bus string such as 'local:NAME', got {channel!r}"
            )
        self._lib = load_library()
        # The library's handle is for one thread at a time: every call holds this lock.
        self._lock = threading.Lock()
        # A spin longer than a receive slice would hold the lock past it.
        spin_us = max(0, min(int(spin_us), 10_000))
        h = self._lib.amb_bus_open(channel.encode(), spin_us)
        if not h:
            raise can.CanInitializationError(f"amb: {_error(self._lib)}")
        self._h = h
        self._buf = ctypes.create_string_buffer(_CANFD_MTU)
        self._ts = ctypes.c_uint64(0)
        self.channel = channel
        self.channel_info = f"amb-hil bench bus {channel}"
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        super().__init__(channel=channel, **kwargs)

    def _recv_internal(self, timeout):
        forever = timeout is None or math.isinf(timeout)
        deadline = None if forever else time.monotonic() + max(0.0, timeout)
        while True:
            left = self._SLICE_S if forever else max(0.0, deadline - time.monotonic())
            with self._lock:
                if self._h is None:
                    raise can.CanOperationError("amb: the bus is shut down")
                us = int(min(left, self._SLICE_S) * 1e6)
                n = self._lib.amb_bus_recv(self._h, self._buf, us, ctypes.byref(self._ts))
                if n < 0:
                    raise can.CanOperationError(f"amb: {_error(self._lib)}")
                if n > 0:
                    return _decode(self._buf.raw, n, self._ts.value, self.channel), False
            if not forever and time.monotonic() >= deadline:
                return None, False

    def send(self, msg, timeout=None):
        self.send_batch([msg])

    def send_batch(self, msgs):
        """Send frames as one batch: on ``local:`` a reader sees all of them or none."""
        raw = b"".join(_encode(m) for m in msgs)
        with self._lock:
            if self._h is None:
                raise can.CanOperationError("amb: the bus is shut down")
            if self._lib.amb_bus_send(self._h, raw, len(raw), len(msgs)) != 0:
                raise can.CanOperationError(f"amb: {_error(self._lib)}")

    @property
    def missed(self):
        """Frames this node missed (sequence gaps on the bench buses)."""
        with self._lock:
            return int(self._lib.amb_bus_missed(self._h)) if self._h else 0

    def shutdown(self):
        super().shutdown()
        with self._lock:
            if self._h is not None:
                self._lib.amb_bus_close(self._h)
                self._h = None
