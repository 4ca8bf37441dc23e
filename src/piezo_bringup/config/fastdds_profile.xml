<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of every process the project starts (tools/with-env.sh exports it as
  FASTRTPS_DEFAULT_PROFILES_FILE).

  * Transport: UDPv4 on the loopback interface only, no shared memory: every socket of a process
    is bound to 127.0.0.1 (discovery: the multicast group 239.255.0.1, joined on loopback).
    ROS_LOCALHOST_ONLY (or ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) must be unset, as
    tools/with-env.sh does: under it rmw_fastrtps replaces these transports with its own, shared
    memory plus UDPv4 (with sockets also bound to 0.0.0.0 and the machine's address).
    tests/test_dds_profile.py and tests/test_graph.py check the sockets of running processes.
  * Participant lease 6 s (announced every 0.5 s) instead of 20 s (every 3 s): a killed process
    leaves the ROS graph (node names, publisher and subscriber counts) after about 6 s; the monitor
    node and the loop node rely on that to name a node that is gone and to stop safely.  A 2 s
    lease was tried: under full load a busy recorder was now and then declared gone by mistake,
    unmatched and matched again, and the telemetry of one experiment never reached its bag.
  * Writers announce what they have sent (a heartbeat) every 0.1 s instead of every 3 s.  Reliable
    data whose datagrams are lost is repaired only as heartbeats let the reader ask for it again.  A
    node stopped by SIGINT answers its goal and spins for 1 s more before it exits; repairs that need
    a 3 s heartbeat never happen in that second.  tests/test_dds_profile.py: a reader stalled
    during a burst, the writer gone 1 s after its last sample: with 3 s the last sample never
    arrives, with 0.1 s it does, over shared memory (the repair the rare goal left unanswered at a
    graph's SIGINT needs); over this UDP transport both periods repair that burst in time.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>piezo_loopback_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="piezo_participant" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>piezo_loopback_udp</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>6</sec><nanosec>0</nanosec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="piezo_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
