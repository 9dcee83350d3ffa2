<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Opt-in: Fast DDS's own default user-data transport (shared memory between processes on this
  host, UDPv4 on loopback besides it under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST), for real
  time on a loaded machine:

      FASTRTPS_DEFAULT_PROFILES_FILE=$PWD/flexarm_msgs_cfg/flexarm_msgs_cfg/config/fastdds_shm_profile.xml scripts/soak ...

  Measured 2026-12-16 21:33-21:37, a 60 s scripts/soak with its load option (1 kHz driver, 500 Hz
  controller), one after the other: this profile kept control 60 of 60 s, 0 messages lost,
  latency p99 6.3 ms; the nodes' default (fastdds_profile.xml, UDPv4 only) lost control after
  31.4 s, 118,797 messages lost, p99 91 ms. The price: a controller restarted after SIGKILL into
  a running plant can be lost on shared memory (Fast DDS 2.14.5; README, docs/nodes.md
  "Transport"). An empty participant profile: no locator given, every transport makes its own.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="flexarm_nodes_shm" is_default_profile="true">
      <rtps/>
    </participant>
  </profiles>
</dds>
