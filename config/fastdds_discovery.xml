<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for the processes of a graph that nodes join while it runs (a controller or
  an observer started against a running driver, a tool started next to the loop): every
  participant re-announces itself every 0.5 s instead of Fast DDS's default 3 s.

  Why: a participant that joins a running graph learns of the participants already there from
  their announcements. With Fast DDS's defaults the first message of an already running
  publisher reaches a new subscriber either within its first fraction of a second or only
  after the publisher's participant announced itself again, up to 3 s later; a joining node's
  start-up (docs/performance.md, start-up) is then dominated by that wait. The period is set by
  the participants *already running* (the new one's own period does not matter), so the
  profile belongs in the environment of every process of the graph: the driver's too. The cost
  is one participant announcement (a few hundred bytes) per participant and peer every 0.5 s.

  This package's executables use it unless the user configured Fast DDS
  (sensorless_impedance/nodes/launcher.py: default_dds_profile). For other processes of the
  graph (a robot's driver, tools), in the shell that starts them:
      export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/config/fastdds_discovery.xml
  Everything else (transports, ROS_AUTOMATIC_DISCOVERY_RANGE, ROS_STATIC_PEERS) stays as
  rmw_fastrtps sets it. config/fastdds_no_shm.xml carries the same period.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="sensorless_impedance_discovery" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>500000000</nanosec>
          </leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
