<?xml version="1.0"?>
<!--
  Unimation PUMA 560, six revolute joints, with the kinematic and dynamic parameters of Peter
  Corke's Robotics Toolbox model Puma560 (roboticstoolbox-python, models/DH/Puma560.py; the same
  numbers as mdl_puma560.m of the MATLAB toolbox, "params of 8/95"), which come from
    P. Corke and B. Armstrong-Helouvry, "A search for consensus among model parameters reported
    for the PUMA 560 robot", Proc. IEEE ICRA, San Diego, 1994, pp. 1608-1613,
  and, for the joint limits, Wang & Chen, IEEE Trans. RA 7(4), 1991. Base height d1 = 0.672 m
  (mounting surface to shoulder axis) as in the Python toolbox.

  Standard Denavit-Hartenberg, link i from frame i-1 to frame i: Rz(q_i) Tz(d_i) Tx(a_i)
  Rx(alpha_i). Written here as: joint i turns link{i} about z of frame i-1; the fixed joint
  link{i} -> link{i}_dh is Tz(d_i) Tx(a_i) Rx(alpha_i), and link{i}_dh (DH frame i) carries the
  toolbox's mass m, centre of mass r and inertia I (about the centre, in frame i).
    i   d        a       alpha   m     r                        Ixx      Iyy      Izz
    1   0.672    0       pi/2    0     0 0 0                    0        0.35     0
    2   0        0.4318  0       17.4  -0.3638 0.006 0.2275     0.13     0.524    0.539
    3   0.15005  0.0203  -pi/2   4.8   -0.0203 -0.0141 0.070    0.066    0.086    0.0125
    4   0.4318   0       pi/2    0.82  0 0.019 0                1.8e-3   1.3e-3   1.8e-3
    5   0        0       -pi/2   0.34  0 0 0                    0.3e-3   0.4e-3   0.3e-3
    6   0        0       0       0.09  0 0 0.032                0.15e-3  0.15e-3  0.04e-3
  Motor inertia Jm, gear ratio G, motor-side viscous friction B and Coulomb friction Tc:
    Jm = 200e-6 (joints 1-3), 33e-6 (4-6) kg m^2; G = -62.6111, 107.815, -53.7063, 76.0364,
    71.923, 76.686; B = 1.48e-3, 0.817e-3, 1.38e-3, 71.2e-6, 82.6e-6, 36.7e-6 N m s/rad;
    Tc = [0.395 -0.435], [0.126 -0.071], [0.132 -0.105], [11.2e-3 -16.9e-3],
    [9.26e-3 -14.5e-3], [3.96e-3 -10.5e-3] N m (positive, negative direction).
  Reflected to the joint (what this file holds): armature Jm G^2 (fp:armature), viscous friction
  B G^2 (dynamics damping), Coulomb friction |G| (Tc+ - Tc-) / 2 (dynamics friction: URDF has one
  symmetric value; the toolbox's asymmetry is averaged).

  Link 1: Armstrong found no mass for it, and the toolbox gives m1 = 0 with Iyy = 0.35 about
  the joint-1 axis only. Link 1 only ever turns about that axis, and a mass on the axis adds no
  torque, so its mass and its other two moments never enter the dynamics; a URDF needs a
  positive mass and a positive-definite inertia, so link1_dh has 1 kg at its origin (on the
  axis) and 1e-3 kg m^2 about x and z (tests/test_urdf_chain.py checks that they change
  nothing). The tip frame is DH frame 6 (the wrist centre: no tool).
  Effort and velocity limits are not part of the toolbox model: 1000 N m and 10 rad/s are
  placeholders (URDF requires the attributes).
-->
<robot name="puma560" xmlns:fp="https://firmware-py.invalid/urdf">
  <link name="base"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.792526803" upper="2.792526803" effort="1000" velocity="10"/>
    <dynamics damping="5.801821767950799" friction="25.983606500000004"/>
    <fp:armature value="0.784029968642"/>
  </joint>
  <link name="link1"/>
  <joint name="link1_dh_joint" type="fixed">
    <parent link="link1"/><child link="link1_dh"/>
    <origin xyz="0 0 0.672" rpy="1.5707963267948966 0 0"/>
  </joint>
  <link name="link1_dh">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.35" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1_dh"/><child link="link2"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.7853981634" upper="3.926990817" effort="1000" velocity="10"/>
    <dynamics damping="9.496868641825" friction="10.6197775"/>
    <fp:armature value="2.324814845"/>
  </joint>
  <link name="link2"/>
  <joint name="link2_dh_joint" type="fixed">
    <parent link="link2"/><child link="link2_dh"/>
    <origin xyz="0.4318 0 0" rpy="0 0 0"/>
  </joint>
  <link name="link2_dh">
    <inertial>
      <origin xyz="-0.3638 0.006 0.2275" rpy="0 0 0"/>
      <mass value="17.4"/>
      <inertia ixx="0.13" ixy="0" ixz="0" iyy="0.524" iyz="0" izz="0.539"/>
    </inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2_dh"/><child link="link3"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.926990817" upper="0.7853981634" effort="1000" velocity="10"/>
    <dynamics damping="3.9804259903721997" friction="6.36419655"/>
    <fp:armature value="0.5768733319380001"/>
  </joint>
  <link name="link3"/>
  <joint name="link3_dh_joint" type="fixed">
    <parent link="link3"/><child link="link3_dh"/>
    <origin xyz="0.0203 0 0.15005" rpy="-1.5707963267948966 0 0"/>
  </joint>
  <link name="link3_dh">
    <inertial>
      <origin xyz="-0.0203 -0.0141 0.07" rpy="0 0 0"/>
      <mass value="4.8"/>
      <inertia ixx="0.066" ixy="0" ixz="0" iyy="0.086" iyz="0" izz="0.0125"/>
    </inertial>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3_dh"/><child link="link4"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.919862177" upper="2.967059728" effort="1000" velocity="10"/>
    <dynamics damping="0.411645229697152" friction="1.06831142"/>
    <fp:armature value="0.19079062612368"/>
  </joint>
  <link name="link4"/>
  <joint name="link4_dh_joint" type="fixed">
    <parent link="link4"/><child link="link4_dh"/>
    <origin xyz="0 0 0.4318" rpy="1.5707963267948966 0 0"/>
  </joint>
  <link name="link4_dh">
    <inertial>
      <origin xyz="0 0.019 0" rpy="0 0 0"/>
      <mass value="0.82"/>
      <inertia ixx="0.0018" ixy="0" ixz="0" iyy="0.0013" iyz="0" izz="0.0018"/>
    </inertial>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4_dh"/><child link="link5"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.745329252" upper="1.745329252" effort="1000" velocity="10"/>
    <dynamics damping="0.4272830209354" friction="0.85444524"/>
    <fp:armature value="0.17070629165700002"/>
  </joint>
  <link name="link5"/>
  <joint name="link5_dh_joint" type="fixed">
    <parent link="link5"/><child link="link5_dh"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
  </joint>
  <link name="link5_dh">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.34"/>
      <inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0003"/>
    </inertial>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5_dh"/><child link="link6"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-4.64257581" upper="4.64257581" effort="1000" velocity="10"/>
    <dynamics damping="0.2158232532732" friction="0.55443978"/>
    <fp:armature value="0.19406450566800004"/>
  </joint>
  <link name="link6"/>
  <joint name="link6_dh_joint" type="fixed">
    <parent link="link6"/><child link="link6_dh"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="link6_dh">
    <inertial>
      <origin xyz="0 0 0.032" rpy="0 0 0"/>
      <mass value="0.09"/>
      <inertia ixx="0.00015" ixy="0" ixz="0" iyy="0.00015" iyz="0" izz="4e-05"/>
    </inertial>
  </link>
</robot>
