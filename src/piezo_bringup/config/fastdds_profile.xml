<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of every process the project starts (tools/with-env.sh exports it).
  Discovery stays on loopback through ROS_LOCALHOST_ONLY; this profile only shortens the
  participant lease, so that a process killed without a goodbye (SIGKILL, a crash, power loss)
  is dropped from the ROS graph -- node names, publisher and subscriber counts -- after 2 s
  instead of Fast DDS's default 20 s.  The monitor node and the loop node rely on that to name a
  node that is gone and to stop safely.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="piezo_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>2</sec><nanosec>0</nanosec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>400000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
