<?xml version="1.0"?>
<!--
  Franka Emika Panda, seven revolute joints (arm only, no hand), written for firmware_py from
  published numbers (not a copy of franka_description or example-robot-data):

  Kinematics: the modified (Craig) Denavit-Hartenberg table of the Panda (Franka Emika's
  documentation; the same table as Load_Franka_DH.m of Gaz et al.'s repository below), link i
  from frame i-1 to frame i: Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(q_i) Tz(d_i), written as the URDF
  origin xyz = (a_{i-1}, -sin(alpha_{i-1}) d_i, cos(alpha_{i-1}) d_i), rpy = (alpha_{i-1}, 0, 0):
    i        1      2      3      4       5       6      7      flange
    a_{i-1}  0      0      0      0.0825  -0.0825 0      0.088  0
    d_i      0.333  0      0.316  0       0.384   0      0      0.107
    alpha    0      -pi/2  pi/2   pi/2    -pi/2   pi/2   pi/2   0
  Limits (Franka Emika's datasheet): q_min/q_max as below, qd_max 2.175 (joints 1-4) and
  2.61 rad/s (5-7), tau_max 87 (1-4) and 12 N m (5-7); rated payload 3 kg.

  Dynamics: C. Gaz, M. Cognetti, A. Oliva, P. Robuffo Giordano, A. De Luca, "Dynamic
  Identification of the Franka Emika Panda Robot With Retrieval of Feasible Parameters Using
  Penalty-Based Optimization", IEEE Robotics and Automation Letters 4(4), 2019, pp. 4147-4154,
  supplementary material Tables VIII (mass, centre of mass in frame i) and IX (inertia about
  the centre of mass, frame axes: xx xy xz yy yz zz), as transcribed in the authors' repository
  (marcocognetti/FrankaEmikaPandaDynModel, matlab/ConvertDynPars2VREP/DynPars2VREP.m).
  The centre of mass of link 1 has z = 0 there; link 1 only turns about its own z axis, so that
  coordinate never enters the dynamics. No rotor inertia is identified separately (armature 0).
  Friction (Gaz et al.): tau_f = fc1 / (1 + exp(-fc2 (qd + fc3))) - fc1 / (1 + exp(-fc2 fc3))
  = (fc1 / 2) (tanh((qd + fc3) / w) - tanh(fc3 / w)), w = 2 / fc2, with
    fc1 = 0.54615 0.87224 0.64068 1.2794 0.83904 0.30301 0.56489
    fc2 = 5.1181 9.0657 10.136 5.5903 8.3469 17.133 10.336
    fc3 = 0.039533 0.025882 -0.04607 0.036194 0.026226 -0.021047 0.0035526.
  URDF's <dynamics friction> holds the Coulomb level fc1 / 2; the plant's Panda friction
  (width w and offset fc3 too) is in firmware_py/model/robots/__init__.py.
  The tip frame is the flange (d = 0.107 m beyond frame 7).
-->
<robot name="panda">
  <link name="base"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
    <dynamics damping="0" friction="0.273075"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.003875 0.002081 0" rpy="0 0 0"/>
      <mass value="4.970684"/>
      <inertia ixx="0.70337" ixy="-0.000139" ixz="0.006772" iyy="0.70661" iyz="0.019169" izz="0.009117"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" effort="87" velocity="2.175"/>
    <dynamics damping="0" friction="0.43612"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="-0.003141 -0.02872 0.003495" rpy="0 0 0"/>
      <mass value="0.646926"/>
      <inertia ixx="0.007962" ixy="-0.003925" ixz="0.010254" iyy="0.02811" iyz="0.000704" izz="0.025995"/>
    </inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
    <dynamics damping="0" friction="0.32034"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0.027518 0.039252 -0.066502" rpy="0 0 0"/>
      <mass value="3.228604"/>
      <inertia ixx="0.037242" ixy="-0.004761" ixz="-0.011396" iyy="0.036155" iyz="-0.012805" izz="0.01083"/>
    </inertial>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/><child link="link4"/>
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" effort="87" velocity="2.175"/>
    <dynamics damping="0" friction="0.6397"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="-0.05317 0.104419 0.027454" rpy="0 0 0"/>
      <mass value="3.587895"/>
      <inertia ixx="0.025853" ixy="0.007796" ixz="-0.001332" iyy="0.019552" iyz="0.008641" izz="0.028323"/>
    </inertial>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4"/><child link="link5"/>
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
    <dynamics damping="0" friction="0.41952"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="-0.011953 0.041065 -0.038437" rpy="0 0 0"/>
      <mass value="1.225946"/>
      <inertia ixx="0.035549" ixy="-0.002117" ixz="-0.004037" iyy="0.029474" iyz="0.000229" izz="0.008627"/>
    </inertial>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5"/><child link="link6"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" effort="12" velocity="2.61"/>
    <dynamics damping="0" friction="0.151505"/>
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0.060149 -0.014117 -0.010517" rpy="0 0 0"/>
      <mass value="1.666555"/>
      <inertia ixx="0.001964" ixy="0.000109" ixz="-0.001158" iyy="0.004354" iyz="0.000341" izz="0.005433"/>
    </inertial>
  </link>
  <joint name="joint7" type="revolute">
    <parent link="link6"/><child link="link7"/>
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
    <dynamics damping="0" friction="0.282445"/>
  </joint>
  <link name="link7">
    <inertial>
      <origin xyz="0.010517 -0.004252 0.061597" rpy="0 0 0"/>
      <mass value="0.735522"/>
      <inertia ixx="0.012516" ixy="-0.000428" ixz="-0.001196" iyy="0.010027" iyz="-0.000741" izz="0.004815"/>
    </inertial>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="link7"/><child link="flange"/>
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
  </joint>
  <link name="flange"/>
</robot>
