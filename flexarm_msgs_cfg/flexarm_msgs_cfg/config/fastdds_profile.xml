<?xml version="1.0" encoding="UTF-8" ?>
<!--
  The flexarm nodes' Fast DDS profile (node_support.dds_environment points
  FASTRTPS_DEFAULT_PROFILES_FILE here unless the user set that variable; the user's file wins).

  User data over UDPv4 on 127.0.0.1 only, never over shared memory. rmw_fastrtps (Jazzy) under
  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST registers a shared-memory and a UDPv4 transport itself
  and leaves the default unicast locators to this profile; given none, every transport creates
  one, so readers announced a shared-memory port. Fast DDS 2.14.5's shared-memory transport can
  lose a controller restarted after SIGKILL: the new participant takes the dead one's id, so its
  port, re-creates the port segment, and the plant keeps writing into its old mapping; or the
  plant, at SCHED_FIFO, finds the starting controller's port unresponsive for 1 s and re-creates
  the live port (docs/nodes.md, "Transport"). With this locator the nodes open no
  shared-memory port, and discovery (metatraffic) is UDP on loopback as before.

  The UDPv4 transport is our own so that its sockets get 4 MiB buffers (the kernel caps the
  request at net.core.rmem_max / wmem_max, then doubles it). rmw_fastrtps under LOCALHOST still
  adds its shared-memory and a default UDPv4 transport beside it; the receivers on the
  participant's ports are this one's (bound to 127.0.0.1, 8 MiB measured), the other adds send
  sockets with the default buffers (a loopback send does not queue: the datagram goes straight
  into the receiver's buffer). With the system's default 208 KiB, a
  reader stalled for some tens of ms at 1 kHz (the recorder, SCHED_FIFO one below the nodes
  and so served last, a node throttled by the kernel's real-time budget) overflowed its socket: the
  datagrams were dropped, and a reliable reader then holds every later sample until the gap is
  repaired, up to the writer's next heartbeat. Measured with the soak's load option, 40 s each:
  with the default buffers one run of three lost control after 30.3 s and another lost 3,074
  samples in the recorder; with these, no datagram was dropped (docs/nodes.md, "Socket
  buffers").
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>flexarm_udpv4_loopback</transport_id>
        <type>UDPv4</type>
        <sendBufferSize>4194304</sendBufferSize>
        <receiveBufferSize>4194304</receiveBufferSize>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="flexarm_nodes" is_default_profile="true">
      <rtps>
        <defaultUnicastLocatorList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </defaultUnicastLocatorList>
        <userTransports>
          <transport_id>flexarm_udpv4_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
