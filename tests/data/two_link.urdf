<?xml version="1.0"?>
<!--
  two_link: planar 2-link arm in the vertical x-z plane, for hand-computed tests (tests/test_laws.py).
  Both joints rotate about -y, so q = 0 is horizontal along +x and q > 0 lifts the arm against
  gravity (-z). l1 = 0.5 m; COMs on the link x axes at lc1 = 0.2 m, lc2 = 0.15 m; m1 = 2.0 kg,
  m2 = 1.2 kg; Iyy (about the COM, the joint-axis direction) = 0.03, 0.015 kg.m^2. The other tensor
  entries (ixx, izz, ixz) do not enter the planar dynamics and are there to prove it.
-->
<robot name="two_link">
  <link name="base"/>
  <link name="link1">
    <inertial>
      <origin rpy="0 0 0" xyz="0.2 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.004" ixy="0.0" ixz="0.001" iyy="0.03" iyz="0.0" izz="0.028"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial>
      <origin rpy="0 0 0" xyz="0.15 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.002" ixy="0.0" ixz="-0.0005" iyy="0.015" iyz="0.0" izz="0.014"/>
    </inertial>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin rpy="0 0 0" xyz="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit effort="100.0" lower="-3.14159" upper="3.14159" velocity="10.0"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin rpy="0 0 0" xyz="0.5 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit effort="100.0" lower="-3.14159" upper="3.14159" velocity="10.0"/>
  </joint>
</robot>
