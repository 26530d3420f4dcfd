<?xml version="1.0"?>
<!--
  excavator_arm: boom, stick and bucket of the excavator of Xu, Lv and Lu (2020), Section 5,
  with the values of excavator_control.params.MachineParams (link lengths a1..a4, centres of
  gravity r2..r4 at angles alpha2..alpha4, masses, moments of inertia about the centres of
  gravity) and the limits of ControllerParams (position_min/max, velocity_max, torque_limit as
  effort). test/test_urdf.py checks every value, the forward kinematics and the model's D(q)
  and G(q) against excavator_control, so the two cannot drift apart.

  Frames: base_link is the model frame O1x1z1 (x1 away from the machine, z up); the arm moves
  in its x-z plane. Each link's x axis points from its joint to the next one (boom O2->O3,
  stick O3->O4, bucket O4->tip K); at zero angles every link lies along +x. The joints turn
  about -y, so a positive angle lifts the link's x axis towards +z, as the model's relative
  angles theta2 (boom_joint), theta3 (stick_joint), theta4 (bucket_joint) do. A link's centre
  of gravity lies at (r cos alpha, 0, r sin alpha) in its frame.

  Inertia: the planar model has only the moment about the joint axis (iyy = i_boom, i_stick,
  i_bucket); out-of-plane motion is not modelled, and izz = iyy, ixx = iyy / 10 (a slender
  link's) only make the tensor a physical one for tools that need all three.

  Joint names are those of /joint_states: robot_state_publisher, given this file's text as
  its robot_description parameter (installed as share/excavator_control/urdf/excavator_arm.urdf;
  use_sim_time true in lockstep runs, whose stamps are the plant's /clock), turns the live or
  played-back /joint_states into TF for RViz or Foxglove, fixed frame base_link.
-->
<robot name="excavator_arm">
  <material name="yellow"><color rgba="0.95 0.75 0.1 1"/></material>
  <material name="steel"><color rgba="0.45 0.45 0.5 1"/></material>
  <material name="dark"><color rgba="0.2 0.2 0.2 1"/></material>

  <!-- O1: the model frame; the machine body only as a visual cue -->
  <link name="base_link">
    <visual>
      <origin xyz="-1.2 0 -0.5" rpy="0 0 0"/>
      <geometry><box size="2.6 2.4 1.0"/></geometry>
      <material name="dark"/>
    </visual>
  </link>

  <!-- boom: joint O2, length a2 = 5.16 m, CoG r2 = 2.71 m at alpha2 = 0.2566 rad -->
  <joint name="boom_joint" type="revolute">
    <parent link="base_link"/>
    <child link="boom"/>
    <origin xyz="0.05 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="1.0" effort="500000.0"/>
  </joint>
  <link name="boom">
    <inertial>
      <origin xyz="2.6212704390611377 0 0.6877799686703806" rpy="0 0 0"/>
      <mass value="1566.0"/>
      <inertia ixx="1425.06" ixy="0" ixz="0" iyy="14250.6" iyz="0" izz="14250.6"/>
    </inertial>
    <visual>
      <origin xyz="2.58 0 0" rpy="0 0 0"/>
      <geometry><box size="5.16 0.5 0.45"/></geometry>
      <material name="yellow"/>
    </visual>
  </link>

  <!-- stick: joint O3, length a3 = 2.59 m, CoG r3 = 0.64 m at alpha3 = 0.3316 rad -->
  <joint name="stick_joint" type="revolute">
    <parent link="boom"/>
    <child link="stick"/>
    <origin xyz="5.16 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="1.0" effort="250000.0"/>
  </joint>
  <link name="stick">
    <inertial>
      <origin xyz="0.6051345049409453 0 0.20835601966316442" rpy="0 0 0"/>
      <mass value="735.0"/>
      <inertia ixx="72.77000000000001" ixy="0" ixz="0" iyy="727.7" iyz="0" izz="727.7"/>
    </inertial>
    <visual>
      <origin xyz="1.295 0 0" rpy="0 0 0"/>
      <geometry><box size="2.59 0.5 0.35"/></geometry>
      <material name="yellow"/>
    </visual>
  </link>

  <!-- bucket: joint O4, length a4 = 1.33 m, CoG r4 = 0.65 m at alpha4 = 0.3944 rad -->
  <joint name="bucket_joint" type="revolute">
    <parent link="stick"/>
    <child link="bucket"/>
    <origin xyz="2.59 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="2.0" effort="150000.0"/>
  </joint>
  <link name="bucket">
    <inertial>
      <origin xyz="0.6000977340300622 0 0.24976530906429903" rpy="0 0 0"/>
      <mass value="432.0"/>
      <inertia ixx="22.46" ixy="0" ixz="0" iyy="224.6" iyz="0" izz="224.6"/>
    </inertial>
    <visual>
      <origin xyz="0.665 0 0" rpy="0 0 0"/>
      <geometry><box size="1.33 0.9 0.3"/></geometry>
      <material name="steel"/>
    </visual>
  </link>

  <!-- K: the bucket tip, a4 = 1.33 m along the bucket x axis -->
  <joint name="bucket_tip_joint" type="fixed">
    <parent link="bucket"/>
    <child link="bucket_tip"/>
    <origin xyz="1.33 0 0" rpy="0 0 0"/>
  </joint>
  <link name="bucket_tip"/>
</robot>
