<?xml version="1.0"?>
<!--
  A planar 2R arm on a prismatic, spring-mounted base (paper Fig. 2, Section 2.1).

  Conventions (DESIGN.md): world y is up and gravity points along -y; the base joint x_b slides
  along +y and is measured from the unstretched spring; theta1 is measured from +x about +z with
  joint 1 on the base origin; the link masses m1, m2 are point masses at the link ends. With these,
  the tip is x2 = a1 cos(theta1) + a2 cos(theta1 + theta2),
             y2 = a1 sin(theta1) + a2 sin(theta1 + theta2) + x_b       (paper Eq. 30).

  The spring Kb, the damper Cb and gravity g are not URDF elements: they live in the parameter
  file beside this one, which is also the only place any numeric value is given. Every argument
  below is required; oscarm passes them from urdf/params/*.toml.
-->
<robot name="arm2r_on_spring_base" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:arg name="a1" default=""/>
  <xacro:arg name="a2" default=""/>
  <xacro:arg name="m1" default=""/>
  <xacro:arg name="m2" default=""/>
  <xacro:arg name="Mb" default=""/>
  <xacro:arg name="x_b_range" default=""/>

  <xacro:property name="a1" value="$(arg a1)"/>
  <xacro:property name="a2" value="$(arg a2)"/>
  <xacro:property name="x_b_range" value="$(arg x_b_range)"/>

  <!-- A point mass: all of the mass at the link frame offset, no rotational inertia. -->
  <xacro:macro name="point_mass" params="mass x">
    <inertial>
      <origin xyz="${x} 0 0" rpy="0 0 0"/>
      <mass value="${mass}"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </xacro:macro>

  <link name="world"/>

  <joint name="x_b" type="prismatic">
    <parent link="world"/>
    <child link="base"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="${-x_b_range}" upper="${x_b_range}" effort="1000" velocity="10"/>
  </joint>

  <link name="base">
    <xacro:point_mass mass="$(arg Mb)" x="0"/>
  </link>

  <joint name="theta1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="${-pi}" upper="${pi}" effort="100" velocity="20"/>
  </joint>

  <link name="link1">
    <xacro:point_mass mass="$(arg m1)" x="${a1}"/>
  </link>

  <joint name="theta2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="${a1} 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="${-pi}" upper="${pi}" effort="100" velocity="20"/>
  </joint>

  <link name="link2">
    <xacro:point_mass mass="$(arg m2)" x="${a2}"/>
  </link>

  <joint name="tip_joint" type="fixed">
    <parent link="link2"/>
    <child link="tip"/>
    <origin xyz="${a2} 0 0" rpy="0 0 0"/>
  </joint>

  <link name="tip"/>
</robot>
