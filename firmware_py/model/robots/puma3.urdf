<?xml version="1.0"?>
<!--
  The thesis's arm: the first three links of a PUMA 560 (S. Jung, Neural Network Controllers for
  Robot Manipulators, PhD thesis, UC Davis, 1996, Appendix B, Table B.1; conventions of
  shared/SPEC.md section 1, the ones firmware_py/model/kinematics.py and dynamics.py use).

  L1 = 0.673 m, L2 = L3 = 0.432 m; M1 = 30.0, M2 = 15.91, M3 = 11.36 kg; g = 9.81 m/s^2.
  Joint 1 turns about the vertical axis; joints 2 and 3 about the horizontal axis -y of their
  parent (so q2 > 0 raises the arm: z = L1 + L2 S2 + L3 S23). Links 2 and 3 are uniform
  slender rods ((1/12) M L^2 about the centre, (1/3) M L^2 about the joint); link 1 is a
  vertical rod on the joint-1 axis.

  A slender rod has no inertia about its own axis, and the thesis's model (and the closed form
  in firmware_py/model) uses exactly that. A URDF link needs a positive-definite inertia, so
  each rod gets 1e-14 kg m^2 about its own axis (a rod of ~40 nm radius): that changes D(q)
  by at most 3e-14 kg m^2 and tau = D qdd + h by 1e-13 N m at |qd| = 3 rad/s, within 1e-12 of the
  closed form relative to its largest entry (tests/test_urdf_chain.py). The tip frame is the end of link 3; the thesis's 10 kg payload is
  not part of this (nominal) model.
-->
<robot name="puma3">
  <link name="base"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="10000" velocity="100"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 0.3365" rpy="0 0 0"/>
      <mass value="30.0"/>
      <inertia ixx="1.1323225" ixy="0" ixz="0" iyy="1.1323225" iyz="0" izz="1e-14"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0.673" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.14159" upper="3.14159" effort="10000" velocity="100"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.216 0 0" rpy="0 0 0"/>
      <mass value="15.91"/>
      <inertia ixx="1e-14" ixy="0" ixz="0" iyy="0.24743232" iyz="0" izz="0.24743232"/>
    </inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0.432 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.14159" upper="3.14159" effort="10000" velocity="100"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0.216 0 0" rpy="0 0 0"/>
      <mass value="11.36"/>
      <inertia ixx="1e-14" ixy="0" ixz="0" iyy="0.17667072" iyz="0" izz="0.17667072"/>
    </inertial>
  </link>
  <joint name="tip_joint" type="fixed">
    <parent link="link3"/><child link="tip"/>
    <origin xyz="0.432 0 0" rpy="0 0 0"/>
  </joint>
  <link name="tip"/>
</robot>
