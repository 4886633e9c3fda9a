<?xml version="1.0"?>
<!--
  KUKA LBR iiwa 7 R800, written for ramsd from published data (see README.md in this folder).

  Frames: link_0 is the robot base (z up, origin on the mounting face); link_i moves with joint Ai;
  "flange" is the bare media-flange face, 0.035 m past the A7 joint frame, 1.266 m above the
  base in the zero pose. Link frames and inertial values follow lbr-stack/lbr_fri_ros2_stack
  (lbr_description/urdf/iiwa7/iiwa7_description.xacro, CAD-derived via fusion2urdf,
  Apache-2.0; link masses sum to 23.9 kg, KUKA's figure). Limits are KUKA's data sheet values
  (position +-170/120/170/120/170/120/175 deg, velocity 98/98/100/130/140/180/180 deg/s,
  torque 176/176/110/110/110/40/40 Nm), converted to rad and rad/s.

  Collision: one capsule per link, written as a <cylinder> because urdfdom does not parse
  <capsule>. devices/iiwa/model.py replaces each of these cylinders by a coal.Capsule of the
  same radius and length (length = the straight part, i.e. the distance between the two
  cap centres). Other URDF consumers see the (smaller) cylinders: use model.py for collision.
  Each capsule's straight part runs from the link's own joint to its child joint.
-->
<robot name="lbr_iiwa7_r800">

  <link name="link_0">
    <inertial>
      <origin xyz="-0.012857 0.0 0.069964" rpy="0 0 0"/>
      <mass value="4.855658"/>
      <inertia ixx="0.017839" ixy="0.0" ixz="0.000781" iyy="0.022294" iyz="0.0" izz="0.021334"/>
    </inertial>
    <collision name="link_0_capsule">
      <origin xyz="0.0 0.0 0.075" rpy="0 0 0"/>
      <geometry><cylinder radius="0.11" length="0.05"/></geometry>
    </collision>
  </link>

  <joint name="A1" type="revolute">
    <parent link="link_0"/>
    <child link="link_1"/>
    <origin xyz="0.0 0.0 0.1475" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="176.0" velocity="1.710422666954443"/>
  </joint>

  <link name="link_1">
    <inertial>
      <origin xyz="0.0 -0.034819 0.123299" rpy="0 0 0"/>
      <mass value="3.394011"/>
      <inertia ixx="0.021383" ixy="0.0" ixz="0.0" iyy="0.020403" iyz="0.003797" izz="0.007563"/>
    </inertial>
    <collision name="link_1_capsule">
      <origin xyz="0.0 -0.00525 0.09625" rpy="0.054491456 0 0"/>
      <geometry><cylinder radius="0.10" length="0.192786"/></geometry>
    </collision>
  </link>

  <joint name="A2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0.0 -0.0105 0.1925" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="176.0" velocity="1.710422666954443"/>
  </joint>

  <link name="link_2">
    <inertial>
      <origin xyz="0.0 0.039793 0.086944" rpy="0 0 0"/>
      <mass value="4.031991"/>
      <inertia ixx="0.031697" ixy="0.0" ixz="0.0" iyy="0.03008" iyz="0.005889" izz="0.009666"/>
    </inertial>
    <collision name="link_2_capsule">
      <origin xyz="0.0 0.00525 0.10375" rpy="-0.050559285 0 0"/>
      <geometry><cylinder radius="0.10" length="0.207765"/></geometry>
    </collision>
  </link>

  <joint name="A3" type="revolute">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="0.0 0.0105 0.2075" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="110.0" velocity="1.7453292519943295"/>
  </joint>

  <link name="link_3">
    <inertial>
      <origin xyz="0.0 0.034819 0.123299" rpy="0 0 0"/>
      <mass value="3.394011"/>
      <inertia ixx="0.021383" ixy="0.0" ixz="0.0" iyy="0.020403" iyz="-0.003797" izz="0.007563"/>
    </inertial>
    <collision name="link_3_capsule">
      <origin xyz="0.0 0.00525 0.09625" rpy="-0.054491456 0 0"/>
      <geometry><cylinder radius="0.095" length="0.192786"/></geometry>
    </collision>
  </link>

  <joint name="A4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="0.0 0.0105 0.1925" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="110.0" velocity="2.2689280275926285"/>
  </joint>

  <link name="link_4">
    <inertial>
      <origin xyz="0.0 -0.039793 0.086944" rpy="0 0 0"/>
      <mass value="4.031989"/>
      <inertia ixx="0.031695" ixy="0.0" ixz="0.0" iyy="0.030079" iyz="-0.005889" izz="0.009665"/>
    </inertial>
    <collision name="link_4_capsule">
      <origin xyz="0.0 -0.00525 0.10375" rpy="0.050559285 0 0"/>
      <geometry><cylinder radius="0.095" length="0.207765"/></geometry>
    </collision>
  </link>

  <joint name="A5" type="revolute">
    <parent link="link_4"/>
    <child link="link_5"/>
    <origin xyz="0.0 -0.0105 0.2075" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="110.0" velocity="2.443460952792061"/>
  </joint>

  <link name="link_5">
    <inertial>
      <origin xyz="0.0 -0.029824 0.076267" rpy="0 0 0"/>
      <mass value="1.529239"/>
      <inertia ixx="0.008485" ixy="0.0" ixz="0.0" iyy="0.007136" iyz="0.002806" izz="0.003848"/>
    </inertial>
    <collision name="link_5_capsule">
      <origin xyz="0.0 -0.03535 0.09625" rpy="0.351978925 0 0"/>
      <geometry><cylinder radius="0.09" length="0.205073"/></geometry>
    </collision>
  </link>

  <joint name="A6" type="revolute">
    <parent link="link_5"/>
    <child link="link_6"/>
    <origin xyz="0.0 -0.0707 0.1925" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="40.0" velocity="3.141592653589793"/>
  </joint>

  <link name="link_6">
    <inertial>
      <origin xyz="0.0 0.07102 0.00495" rpy="0 0 0"/>
      <mass value="2.403626"/>
      <inertia ixx="0.007067" ixy="0.0" ixz="0.0" iyy="0.006804" iyz="0.000311" izz="0.004629"/>
    </inertial>
    <collision name="link_6_capsule">
      <origin xyz="0.0 0.03535 0.0455" rpy="-0.660510404 0 0"/>
      <geometry><cylinder radius="0.085" length="0.115237"/></geometry>
    </collision>
  </link>

  <joint name="A7" type="revolute">
    <parent link="link_6"/>
    <child link="link_7"/>
    <origin xyz="0.0 0.0707 0.091" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0543261909900767" upper="3.0543261909900767" effort="40.0" velocity="3.141592653589793"/>
  </joint>

  <link name="link_7">
    <inertial>
      <origin xyz="0.000003 -0.000002 0.013782" rpy="0 0 0"/>
      <mass value="0.259474"/>
      <inertia ixx="0.000171" ixy="0.0" ixz="0.0" iyy="0.000171" iyz="0.0" izz="0.000299"/>
    </inertial>
    <collision name="link_7_capsule">
      <origin xyz="0.0 0.0 0.0175" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.035"/></geometry>
    </collision>
  </link>

  <joint name="flange_joint" type="fixed">
    <parent link="link_7"/>
    <child link="flange"/>
    <origin xyz="0.0 0.0 0.035" rpy="0 0 0"/>
  </joint>

  <link name="flange"/>

</robot>
