<?xml version="1.0"?>
<!-- planar_4r: a planar 4-DOF arm, written for this project: uniform aluminium-like slender links.
     It moves in the x-y plane; all joint axes are along z and each link frame points along +x
     (same layout as paper_3r). The plane is VERTICAL: cosim configs for this arm use
     gravity (0, -9.81, 0), i.e. gravity along -y.
     Lengths  l = 0.25, 0.2, 0.15, 0.1 m; centre of mass at mid-length (l/2 along +x).
     Masses   m = 4, 3, 2, 1 kg.
     izz = m l^2 / 12 (slender rod about its centre), written as the decimals below
           (0.020833333, 0.01, 0.00375, 0.00083333333 kg m^2); iyy = izz; ixx = 1e-4
           (small, thin-rod axial inertia; physically consistent: ixx <= iyy + izz).
     Limits: effort 60, 40, 20, 10 N m; position +-2.9 rad; velocity 5 rad/s.
     The tip frame is at the end of link 4 (fixed joint tip_joint). -->
<robot name="planar_4r">
  <link name="base"/>
  <link name="link1">
    <inertial>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.020833333" iyz="0" izz="0.020833333"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <mass value="3.0"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>
    </inertial>
  </link>
  <link name="link3">
    <inertial>
      <origin xyz="0.075 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.00375" iyz="0" izz="0.00375"/>
    </inertial>
  </link>
  <link name="link4">
    <inertial>
      <origin xyz="0.05 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.00083333333" iyz="0" izz="0.00083333333"/>
    </inertial>
  </link>
  <link name="tip"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="60" velocity="5"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.25 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="40" velocity="5"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="20" velocity="5"/>
  </joint>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0.15 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="10" velocity="5"/>
  </joint>
  <joint name="tip_joint" type="fixed">
    <parent link="link4"/>
    <child link="tip"/>
    <origin xyz="0.1 0 0" rpy="0 0 0"/>
  </joint>
</robot>
