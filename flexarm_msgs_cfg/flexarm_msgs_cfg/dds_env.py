"""The DDS settings every flexarm participant gets unless the user chose otherwise
(`dds_environment`, called before rclpy.init by the nodes' `node_support.run_main`, the
recorder, the launcher's logger, the test and soak probes; imports no rclpy)."""
from __future__ import annotations

import os

PUBLICATION_MODE_ENV = "RMW_FASTRTPS_PUBLICATION_MODE"
PROFILES_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"       # read by Fast DDS 2.14 at the first participant
# the nodes' profile: user data over UDPv4 on 127.0.0.1 with large socket buffers, no
# shared-memory port (config/ and share/flexarm_msgs_cfg/config/)
DDS_PROFILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "config",
                           "fastdds_profile.xml")
# the profile Fast DDS loads from the working directory when PROFILES_ENV is unset: the user's too
CWD_PROFILE = "DEFAULT_FASTRTPS_PROFILES.xml"
# the socket buffers DDS_PROFILE asks for (its sendBufferSize, receiveBufferSize); the kernel
# caps a request at net.core.rmem_max / wmem_max
SOCKET_BUFFER_BYTES = 4 * 1024 * 1024


def dds_environment(environ, cwd: str = ".") -> None:
    """The DDS settings of a flexarm participant (in ``environ``, before rclpy.init), unless
    the user set them:

    - Fast DDS publishes from the calling thread (SYNCHRONOUS). Its default hands every sample
      to the async writer thread, which stays at normal scheduling (`node_support.NORMAL_THREADS`): in 1 kHz
      real-time runs at load 6-7 the plant then got commands 184-228 ms after its state (p50,
      two runs) and lost control, against 1.9-2.3 ms and tracking when published synchronously.
    - Fast DDS loads `DDS_PROFILE`: user data over UDPv4 on loopback, not shared memory, whose
      ports in Fast DDS 2.14.5 a controller restarted after SIGKILL into a running plant could
      lose for good (the plant writing into a replaced port segment; README, docs/nodes.md
      "Transport"), through a UDPv4 transport of its own with `SOCKET_BUFFER_BYTES` socket
      buffers (the default 208 KiB overflowed under load; docs/nodes.md "Socket buffers",
      `socket_buffer_shortfall`). A user's own profile wins: `PROFILES_ENV` set (not empty;
      Fast DDS cannot load an empty name) or a `CWD_PROFILE` in ``cwd``, which Fast DDS loads
      by itself."""
    environ.setdefault(PUBLICATION_MODE_ENV, "SYNCHRONOUS")
    if not environ.get(PROFILES_ENV) and not os.path.isfile(os.path.join(cwd, CWD_PROFILE)):
        environ[PROFILES_ENV] = DDS_PROFILE


def socket_buffer_shortfall(environ, proc_sys: str = "/proc/sys") -> str:
    """One warning line when the kernel caps the socket buffers of `DDS_PROFILE` below what it
    asks for (a stock Linux allows 208 KiB), else "" (also when a user's own profile is in use
    or the limits cannot be read). With small buffers a reader stalled for some tens of ms at
    1 kHz drops datagrams, and a reliable reader holds every later sample until the gap is
    repaired (config/fastdds_profile.xml)."""
    if environ.get(PROFILES_ENV) != DDS_PROFILE:
        return ""
    low = {}
    for name in ("rmem_max", "wmem_max"):
        try:
            with open(os.path.join(proc_sys, "net", "core", name)) as fh:
                value = int(fh.read().split()[0])
        except (OSError, ValueError, IndexError):
            continue
        if value < SOCKET_BUFFER_BYTES:
            low[name] = value
    if not low:
        return ""
    return (", ".join(f"net.core.{n} = {v}" for n, v in low.items())
            + f" B caps the UDP socket buffers below the {SOCKET_BUFFER_BYTES} B the nodes' DDS "
            "profile asks for: under load a full buffer drops samples and reliable topics stall "
            "until repaired; raise it: sudo sysctl -w "
            + " ".join(f"net.core.{n}={SOCKET_BUFFER_BYTES}" for n in low))
