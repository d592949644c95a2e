<?xml version="1.0"?>
<!-- paper_3r: the planar 3-DOF arm of the paper's Table 1 (copied from tests/data/paper_3r.urdf,
     every number identical). It moves in the x-y plane; all joint axes are along z and each link
     frame points along +x. Lengths 0.3 / 0.25 / 0.2 m, centres of mass at 0.15 / 0.125 / 0.1 m,
     masses 20 / 10 / 10 kg, izz 0.15 / 0.0521 / 0.0333 kg m^2 (Table 1).
     Only izz matters for planar motion; ixx and iyy are set equal to it.
     Torque limits: joint1 200 N m; joints 2 and 3 unlimited (effort 0, cosim convention).
     No position or velocity limits (lower = upper and velocity 0 mean none in cosim), so the
     model is the same as cosim's built-in paper-3r preset.
     Cosim configs for this arm use zero gravity (horizontal plane). -->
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
    <limit effort="200" velocity="0"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <!-- effort 0: no torque limit (cosim convention) -->
    <limit effort="0" velocity="0"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.25 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <!-- effort 0: no torque limit (cosim convention) -->
    <limit effort="0" velocity="0"/>
  </joint>
  <joint name="tip_joint" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
  </joint>
</robot>
