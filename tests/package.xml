<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>speech_hand_tests</name>
  <version>0.1.0</version>
  <description>Whole-graph tests of speech-hand: the nodes as separate processes over real DDS.</description>
  <maintainer email="speech-hand@example.org">speech-hand developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>hand_msgs</exec_depend>
  <exec_depend>hand_bringup</exec_depend>
  <exec_depend>speech_hand_cli</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>audio_capture</test_depend>
  <test_depend>traj_cnn</test_depend>
  <test_depend>hand_driver</test_depend>
  <test_depend>hand_sim</test_depend>
  <test_depend>std_msgs</test_depend>
  <test_depend>sensor_msgs</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
