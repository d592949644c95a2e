<?xml version="1.0"?>
<!-- mixed_5dof: a test chain written for cosim's dynamics checks, not a real robot. It mixes
     revolute and prismatic joints with rotated joint frames (rpy), axes that are not along a
     frame axis, inertia tensors with products of inertia, a massive link on a fixed joint in the
     middle of the chain and a massive link on a fixed branch, so that the URDF import (fixed-
     joint merging) and the prismatic terms of the recursions are exercised against Pinocchio. -->
<robot name="mixed_5dof">
  <link name="base"/>
  <link name="l1">
    <inertial><origin xyz="0.02 0.01 0.05" rpy="0 0 0"/><mass value="2.0"/>
      <inertia ixx="0.02" ixy="0.002" ixz="-0.001" iyy="0.025" iyz="0.0015" izz="0.015"/></inertial>
  </link>
  <link name="l2">
    <inertial><origin xyz="0 0.02 0.08" rpy="0.2 0 0.1"/><mass value="1.5"/>
      <inertia ixx="0.01" ixy="-0.001" ixz="0.0005" iyy="0.012" iyz="0" izz="0.008"/></inertial>
  </link>
  <link name="l2b">
    <inertial><origin xyz="0.01 0 0.03" rpy="0 0.3 0"/><mass value="0.5"/>
      <inertia ixx="0.002" ixy="0.0001" ixz="0" iyy="0.003" iyz="0.0002" izz="0.0025"/></inertial>
  </link>
  <link name="l3">
    <inertial><origin xyz="0.05 0 0" rpy="0 0 0"/><mass value="1.2"/>
      <inertia ixx="0.004" ixy="0" ixz="0.0003" iyy="0.006" iyz="0" izz="0.005"/></inertial>
  </link>
  <link name="sensor">
    <inertial><origin xyz="0 0 0.01" rpy="0 0 0"/><mass value="0.3"/>
      <inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0003" iyz="0" izz="0.0002"/></inertial>
  </link>
  <link name="l4">
    <inertial><origin xyz="0 0.04 0.01" rpy="0 0 0"/><mass value="0.8"/>
      <inertia ixx="0.002" ixy="0.0002" ixz="0" iyy="0.001" iyz="0" izz="0.0025"/></inertial>
  </link>
  <link name="l5">
    <inertial><origin xyz="0.01 0.01 0.03" rpy="0.1 -0.2 0.3"/><mass value="0.6"/>
      <inertia ixx="0.001" ixy="0" ixz="0.0001" iyy="0.0012" iyz="0" izz="0.0008"/></inertial>
  </link>
  <link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="50" velocity="3"/></joint>
  <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.1 0 0.2" rpy="0.3 0 0"/><axis xyz="0.6 0 0.8"/>
    <limit lower="-0.2" upper="0.3" effort="100" velocity="1"/></joint>
  <joint name="f1" type="fixed"><parent link="l2"/><child link="l2b"/>
    <origin xyz="0 0.05 0.1" rpy="0 0.2 0"/></joint>
  <joint name="j3" type="revolute"><parent link="l2b"/><child link="l3"/>
    <origin xyz="0 0 0.15" rpy="0 0 0.5"/><axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" effort="30" velocity="3"/></joint>
  <joint name="fs" type="fixed"><parent link="l3"/><child link="sensor"/>
    <origin xyz="0.02 0.03 0" rpy="0.4 0 0"/></joint>
  <joint name="j4" type="prismatic"><parent link="l3"/><child link="l4"/>
    <origin xyz="0.1 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.1" upper="0.2" effort="60" velocity="1"/></joint>
  <joint name="j5" type="revolute"><parent link="l4"/><child link="l5"/>
    <origin xyz="0 0.1 0.05" rpy="0.1 0.2 0.3"/><axis xyz="0 0.8 0.6"/>
    <limit lower="-3" upper="3" effort="10" velocity="3"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="l5"/><child link="tip"/>
    <origin xyz="0 0 0.08" rpy="0 0.5 0"/></joint>
</robot>
