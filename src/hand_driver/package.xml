<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hand_driver</name>
  <version>0.1.0</version>
  <description>Per-finger PID low-level control of the hand over I2C boards (smbus2) or the simulator.</description>
  <maintainer email="speech-hand@example.org">speech-hand developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>node_common</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-smbus2</exec_depend>
  <!-- i2c_bus:=emulated runs hand_sim's emulated boards (DAC, ADC, bus faults) in front of
       its finger plant, so the ADC reads back a moving finger without hardware. The import
       is lazy: the sim and real-i2c backends never load hand_sim
       (test/test_simulator_dependency.py). -->
  <exec_depend>hand_sim</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
