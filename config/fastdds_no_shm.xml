<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for the processes of a realtime graph on one machine (panda_sim,
  impedance_controller, ekf_observer): UDPv4 on the loopback interface only, no shared-memory
  transport, discovery by unicast to this machine (as ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).

  Why: a participant that sends over shared memory opens the port of every new participant
  it sends to (say a `ros2 topic echo /joint_states` started while the loop runs) at its first
  send, in the thread that publishes, and Fast DDS's health check of an idle port can sleep a
  third of that port's healthy_check_timeout_ms (1000 ms by default: 333 ms) there: inside
  panda_sim's publish() call, which stops the loop for that long. Over UDP there is no port to
  open. See docs/late_joiners.md for when to use it and what it costs.

  Use it in the shells that start the graph's nodes, with the discovery range left to the
  profile (rmw_fastrtps replaces a profile's transports with its own, shared memory included,
  under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST):
      export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/config/fastdds_no_shm.xml
      export ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
  Tools (ros2 topic echo, a recorder) need nothing: they discover the graph as before.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>udpv4_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="sensorless_impedance_no_shm" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>udpv4_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <!-- a joining participant's wait for the running ones: config/fastdds_discovery.xml -->
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>500000000</nanosec>
          </leaseAnnouncement>
        </discovery_config>
        <initialPeersList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
</profiles>
