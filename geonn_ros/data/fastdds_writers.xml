<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS default profile for the processes geonn-ros starts (geonn_ros.ros.launcher.ros_env; not
     used when the caller names a profile file of their own). One setting: a reliable writer's
     heartbeat every 100 ms instead of Fast DDS's 3 s. A reader acknowledges, and asks for what it
     missed, when a heartbeat comes, so with 3 s a node's exit flush (wait_for_all_acked) waited up
     to 3 s and a sample lost under load was repaired up to 3 s later; the cost is a few hundred
     small messages per second across the graph, against tens of thousands of data samples. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="geonn_ros_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
