<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>audio_capture</name>
  <version>0.1.0</version>
  <description>Microphone and WAV-file sources publishing hand_msgs/AudioChunk on /audio/chunks.</description>
  <maintainer email="speech-hand@example.org">speech-hand developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>node_common</exec_depend>
  <exec_depend>hand_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <!-- The microphone source: sounddevice (pip, pinned in requirements.txt) over PortAudio. -->
  <exec_depend>python3-sounddevice</exec_depend>
  <exec_depend>libportaudio2</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
