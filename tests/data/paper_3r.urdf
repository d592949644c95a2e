<?xml version="1.0"?>
<!-- The planar 3-DOF arm of the paper's Table 1, moving in the x-y plane (joint axes along z).
     Only izz matters for planar motion; ixx and iyy are set equal to it. -->
<robot name="paper_3r">
  <link name="base"/>
  <link name="link1">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="20.0"/>
      <inertia ixx="0.15" ixy="0" ixz="0" iyy="0.15" iyz="0" izz="0.15"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <mass value="10.0"/>
      <inertia ixx="0.0521" ixy="0" ixz="0" iyy="0.0521" iyz="0" izz="0.0521"/>
    </inertial>
  </link>
  <link name="link3">
    <inertial>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <mass value="10.0"/>
      <inertia ixx="0.0333" ixy="0" ixz="0" iyy="0.0333" iyz="0" izz="0.0333"/>
    </inertial>
  </link>
  <link name="tip"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.1416" upper="3.1416" effort="200" velocity="10"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.1416" upper="3.1416" effort="1000" velocity="10"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.25 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.1416" upper="3.1416" effort="1000" velocity="10"/>
  </joint>
  <joint name="tip_joint" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
  </joint>
</robot>
