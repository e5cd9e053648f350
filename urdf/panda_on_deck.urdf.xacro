<?xml version="1.0"?>
<!-- A Panda (example-robot-data, its URDF unmodified, with its hand) bolted to a deck that
     heaves (prismatic along gravity), pitches (about the world y axis) and rolls (about x),
     each on its own spring and damper: 3 passive base coordinates and 8 of the arm (7 joints
     and the first finger; the second finger mimics it), 11 in all. -->
<robot name="panda_on_deck" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:arg name="Md" default=""/>
  <link name="sea"/>
  <joint name="heave" type="prismatic">
    <parent link="sea"/><child link="float"/><axis xyz="0 0 1"/>
    <limit lower="-0.5" upper="0.5" effort="10000" velocity="10"/>
  </joint>
  <link name="float">
    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="pitch" type="revolute">
    <parent link="float"/><child link="gimbal"/><axis xyz="0 1 0"/>
    <limit lower="-0.5" upper="0.5" effort="10000" velocity="10"/>
  </joint>
  <link name="gimbal">
    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="roll" type="revolute">
    <parent link="gimbal"/><child link="deck"/><axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="0.5" effort="10000" velocity="10"/>
  </joint>
  <!-- A 1.2 m x 0.8 m deck plate, 5 cm thick, its centre 2.5 cm below the axes. -->
  <link name="deck">
    <inertial>
      <origin xyz="0 0 -0.025"/><mass value="$(arg Md)"/>
      <inertia ixx="${$(arg Md) * (0.8**2 + 0.05**2) / 12}" ixy="0" ixz="0"
               iyy="${$(arg Md) * (1.2**2 + 0.05**2) / 12}" iyz="0" izz="${$(arg Md) * (1.2**2 + 0.8**2) / 12}"/>
    </inertial>
  </link>
  <joint name="mount" type="fixed"><parent link="deck"/><child link="panda_link0"/></joint>
  <xacro:include filename="$(find example-robot-data)/robots/panda_description/urdf/panda.urdf"/>
</robot>
