<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dhc_ros</name>
  <version>0.1.0</version>
  <description>DHC (distributed heuristic MAPF with communication) executed decentralised on ROS 2: a world node, one node per agent, GRU messages over topics.</description>
  <maintainer email="dhc-ros@example.com">dhc_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- requirements.txt's runtime part, as rosdep keys; keys marked pip resolve through pip. -->
  <buildtool_depend>python3-setuptools</buildtool_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rmw_fastrtps_cpp</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <exec_depend>python3-onnxruntime-pip</exec_depend>         <!-- pip: onnxruntime (the agents' backend) -->
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-psutil</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-imageio</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>                <!-- pip: mcap -->
  <exec_depend>python3-mcap-ros2-support-pip</exec_depend>   <!-- pip: mcap-ros2-support -->
  <exec_depend>python3-imageio-ffmpeg-pip</exec_depend>      <!-- pip: imageio-ffmpeg (dhc-render's .mp4) -->
  <exec_depend>python3-ray-pip</exec_depend>                 <!-- pip: ray (dhc-train only) -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-rosbags-pip</test_depend>             <!-- pip: rosbags -->
  <test_depend>python3-onnx-pip</test_depend>                <!-- pip: onnx -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
