/* amb_bus.h: the amb-hil bench bus for C and other languages (libamb_bus.so, crate bus-ffi).
 * Join any bus the bench speaks (local:NAME shared memory, local-sock:NAME, socketcan:IFACE)
 * and exchange frames in the kernel's layout, as on a SocketCAN socket: struct can_frame
 * (16 bytes) and struct canfd_frame (72 bytes, with CANFD_FDF 0x04 set in its flags byte).
 * Every function is for one thread at a time per handle. docs/dut.md is the frame contract. */
#ifndef AMB_BUS_H
#define AMB_BUS_H
#include <stddef.h>
#include <stdint.h>

typedef struct AmbBus AmbBus;

/* Join the bus; spin_us: how long a receive polls before it sleeps on local: (0: at once).
 * NULL on error (amb_bus_last_error says why). */
AmbBus *amb_bus_open(const char *spec, uint32_t spin_us);
/* Leave the bus and free the handle. */
void amb_bus_close(AmbBus *bus);
/* Send n frames laid one after the other in frames (len bytes in all) as one batch.
 * 0, or -1 on error. */
int amb_bus_send(AmbBus *bus, const uint8_t *frames, size_t len, size_t n);
/* Receive one frame into out (72 bytes of room), waiting up to timeout_us (negative: forever).
 * Returns 16 or 72 (the bytes written), 0 on timeout, -1 on error; timestamp_ns may be NULL. */
int amb_bus_recv(AmbBus *bus, uint8_t *out, int64_t timeout_us, uint64_t *timestamp_ns);
/* Frames this node missed (sequence gaps). */
uint64_t amb_bus_missed(const AmbBus *bus);
/* The calling thread's last error. */
const char *amb_bus_last_error(void);

#endif
