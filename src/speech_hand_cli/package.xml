<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>speech_hand_cli</name>
  <version>0.1.0</version>
  <description>The speech-hand command line: the ros2cli stand-ins (run, topic, echo, node, param, bag, view, bench) and the dispatcher of every subcommand.</description>
  <maintainer email="speech-hand@example.org">speech-hand developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>rosidl_parser</exec_depend>
  <exec_depend>node_common</exec_depend>
  <exec_depend>hand_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- launch and demo are hand_bringup's; the dispatcher also runs the subcommands of: -->
  <exec_depend>hand_bringup</exec_depend>
  <exec_depend>audio_capture</exec_depend>
  <exec_depend>traj_cnn</exec_depend>
  <exec_depend>hand_sim</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
