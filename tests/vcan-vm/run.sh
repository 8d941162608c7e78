#!/usr/bin/env bash
# Run a command inside a throwaway VM whose kernel has real SocketCAN (vcan0 up, CAN FD MTU),
# and return its exit code. The VM sees this machine's root filesystem read-only (9p) and
# chroots into it, so binaries built here run unchanged; TMPDIR is a fresh tmpfs (/dev/shm).
#
#   tests/vcan-vm/run.sh COMMAND [ARGS...]
#
# Needs (Debian): qemu-system-x86 busybox-static cpio; the kernel package is downloaded with
# apt-get download and unpacked into the cache, never installed. Cache: $AMB_VM_CACHE
# (default /var/tmp/amb-vm), reused across runs.
set -euo pipefail
[[ $# -ge 1 ]] || { echo "usage: $0 COMMAND [ARGS...]" >&2; exit 2; }
cache=${AMB_VM_CACHE:-/var/tmp/amb-vm}
mkdir -p "$cache"
for t in qemu-system-x86_64 cpio busybox apt-get dpkg; do
  command -v "$t" >/dev/null || { echo "vcan-vm: missing $t (apt-get install qemu-system-x86 busybox-static cpio)" >&2; exit 2; }
done

# 1. Kernel: the version linux-image-amd64 depends on, unpacked once.
kpkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/{print $2; exit}')
[[ -n $kpkg ]] || { echo "vcan-vm: cannot resolve linux-image-amd64 (run apt-get update)" >&2; exit 2; }
kroot=$cache/$kpkg
if [[ ! -d $kroot/lib/modules ]]; then
  tmp=$(mktemp -d "$cache/dl.XXXX")
  (cd "$tmp" && apt-get download "$kpkg" >/dev/null)
  rm -rf "$kroot.part" && dpkg -x "$tmp"/*.deb "$kroot.part" && mv "$kroot.part" "$kroot"
  rm -rf "$tmp"
fi
kver=$(ls "$kroot/lib/modules" | head -n1)
vmlinuz=$kroot/boot/vmlinuz-$kver

# 2. initramfs: busybox + the modules for virtio, 9p and CAN, in dependency order.
mods="virtio_ring virtio virtio_pci_modern_dev virtio_pci_legacy_dev virtio_pci can can-raw can-dev vcan netfs fscache 9pnet 9pnet_virtio 9p"
initrd=$cache/initrd-$kver.gz
if [[ ! -s $initrd || $0 -nt $initrd ]]; then
  ir=$(mktemp -d "$cache/ir.XXXX")
  mkdir -p "$ir"/{bin,dev,proc,sys,host,mods}
  cp "$(command -v busybox)" "$ir/bin/busybox"
  for m in $mods; do
    f=$(find "$kroot/lib/modules/$kver" -name "$m.ko*" | head -n1)
    if [[ -z $f ]]; then
      # Built into this kernel (modules.builtin), nothing to load.
      grep -q "/${m//-/[-_]}.ko$" "$kroot/lib/modules/$kver/modules.builtin" 2>/dev/null || { echo "vcan-vm: module $m not found" >&2; exit 2; }
      continue
    fi
    case $f in
      *.xz) xz -dc "$f" > "$ir/mods/$m.ko" ;;
      *.zst) zstd -qdc "$f" > "$ir/mods/$m.ko" ;;
      *) cp "$f" "$ir/mods/$m.ko" ;;
    esac
    echo "$m" >> "$ir/mods/order"
  done
  cat > "$ir/init" <<'INIT'
#!/bin/busybox sh
/bin/busybox mkdir -p /sbin /usr/bin /usr/sbin
/bin/busybox --install -s
mount -t proc proc /proc; mount -t sysfs sys /sys; mount -t devtmpfs dev /dev
for m in $(cat /mods/order); do insmod /mods/$m.ko || echo "vcan-vm: insmod $m failed"; done
mount -t 9p -o trans=virtio,version=9p2000.L,ro,cache=loose,msize=512000 host /host || { echo AMB_VM_EXIT=97; poweroff -f; }
# Scratch space in the guest's memory at /dev/shm (TMPDIR), never over a host path that may
# hold the working directory (CI clones can live under /tmp).
mkdir -p /dev/shm && mount -t tmpfs shm /dev/shm
mount -t proc proc /host/proc; mount -t sysfs sys /host/sys; mount -o bind /dev /host/dev
cmd=$(cat /proc/cmdline | sed -n 's/.*amb_cmd=\([^ ]*\).*/\1/p')
chroot /host /usr/bin/env TMPDIR=/dev/shm /bin/bash -c "ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 && ip link set up vcan0 && cd \"\$(cat /proc/cmdline | sed -n 's/.*amb_cwd=\([^ ]*\).*/\1/p' | base64 -d)\" && eval \"\$(echo $cmd | base64 -d)\""
echo "AMB_VM_EXIT=$?"
poweroff -f
INIT
  chmod +x "$ir/init"
  (cd "$ir" && find . | cpio -o -H newc 2>/dev/null | gzip -1) > "$initrd.part"
  mv "$initrd.part" "$initrd"
  rm -rf "$ir"
fi

# 3. Boot. The command and working directory travel base64-encoded on the kernel command line.
cmd_b64=$(printf '%q ' "$@" | base64 -w0)
cwd_b64=$(pwd | base64 -w0)
log=$(mktemp "$cache/console.XXXX")
start=$(date +%s)
set +e
timeout "${AMB_VM_TIMEOUT:-1500}" qemu-system-x86_64 -accel tcg -m 2048 -smp 2 -nographic -no-reboot \
  -kernel "$vmlinuz" -initrd "$initrd" \
  -append "console=ttyS0 quiet panic=-1 amb_cmd=$cmd_b64 amb_cwd=$cwd_b64" \
  -virtfs local,path=/,mount_tag=host,security_model=none,readonly=on,multidevs=remap \
  < /dev/null 2>&1 | tee "$log" | tr -d '\r'
set -e
code=$(tr -d '\r' < "$log" | sed -n 's/.*AMB_VM_EXIT=\([0-9]*\).*/\1/p' | tail -n1)
rm -f "$log"
echo "vcan-vm: finished in $(( $(date +%s) - start )) s, exit code ${code:-none}" >&2
[[ -n $code ]] || { echo "vcan-vm: the VM printed no exit code (crash or timeout)" >&2; exit 3; }
exit "$code"
