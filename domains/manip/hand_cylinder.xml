<!-- Paper section 5.2: a BarrettHand-like hand from primitives moves a cylinder on a table.
     A template: domains/manip/model.py fills the placeholders (string.Template) per instance.
     Warm-starting is disabled so that (qpos, qvel, ctrl) is the whole simulator state: a plan
     executed knot by knot from stored states is bit-identical to one executed in one go. -->
<mujoco model="toil_manip">
  <compiler angle="radian" autolimits="true"/>
  <!-- the solver runs to machine precision: with the default tolerance a 1e-15 change in a
       command changed the state after one contact-rich knot by 0.3 (velocities); with it, 1e-3 -->
  <option timestep="$timestep" integrator="implicitfast" cone="elliptic" impratio="10"
          tolerance="1e-15" iterations="500" ls_tolerance="1e-6">
    <flag warmstart="disable"/>
  </option>

  <default>
    <geom condim="4" solref="0.004 1"/>
    <default class="hand">
      <!-- contype 2 / conaffinity 1: the hand touches the table and the cylinder, never itself -->
      <geom contype="2" conaffinity="1" friction="$finger_friction 0.005 0.0001" density="400"/>
      <joint armature="0.01" damping="0.05"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1"/>
    <geom name="table" type="plane" size="$table_half $table_half 0.01" contype="1" conaffinity="1"
          friction="$table_friction 0.005 0.0001" rgba="0.6 0.5 0.4 1"/>
    <site name="goal" pos="$goal_x $goal_y 0.001" size="0.005" rgba="0 1 0 1"/>

    <!-- palm: 3 slides along world axes + yaw/pitch/roll hinges, all position-servoed; the
         hand floats under gravity compensation (gravcomp) as a robot arm would hold it -->
    <body name="palm" childclass="hand" gravcomp="1">
      <joint name="palm_x" type="slide" axis="1 0 0" range="-0.3 0.5" damping="2"/>
      <joint name="palm_y" type="slide" axis="0 1 0" range="-0.3 0.3" damping="2"/>
      <joint name="palm_z" type="slide" axis="0 0 1" range="0.0 0.5" damping="2"/>
      <joint name="palm_yaw" type="hinge" axis="0 0 1" range="-3.2 3.2" damping="0.2"/>
      <joint name="palm_pitch" type="hinge" axis="0 1 0" range="-1.0 1.0" damping="0.2"/>
      <joint name="palm_roll" type="hinge" axis="1 0 0" range="-1.0 1.0" damping="0.2"/>
      <geom name="palm" type="cylinder" size="0.04 0.015" mass="0.6" rgba="0.3 0.3 0.35 1"/>
      <!-- finger 3 (the thumb) faces +x; fingers 1 and 2 sit opposite and spread about the palm normal -->
      <body name="f1_base" pos="$f12_x $f12_y -0.015" euler="0 0 $f1_yaw" gravcomp="1">
        <inertial pos="0 0 0" mass="0.01" diaginertia="1e-6 1e-6 1e-6"/>
        <joint name="f1_spread" type="hinge" axis="0 0 1" range="-0.8 0.8"/>
        <body name="f1_prox" gravcomp="1">
          <joint name="f1_prox" type="hinge" axis="0 1 0" range="-1.0 2.4"/>
          <geom name="f1_prox" type="capsule" fromto="0 0 0 0 0 -${prox_len}" size="$finger_radius" rgba="0.7 0.7 0.75 1"/>
          <body name="f1_dist" pos="0 0 -${prox_len}" gravcomp="1">
            <joint name="f1_dist" type="hinge" axis="0 1 0" range="-0.5 2.0"/>
            <geom name="f1_dist" type="capsule" fromto="0 0 0 0 0 -${dist_len}" size="$finger_radius" rgba="0.7 0.7 0.75 1"/>
            <site name="f1_tip" pos="0 0 -${dist_len}" size="0.004"/>
          </body>
        </body>
      </body>
      <body name="f2_base" pos="$f12_x -${f12_y} -0.015" euler="0 0 -${f1_yaw}" gravcomp="1">
        <inertial pos="0 0 0" mass="0.01" diaginertia="1e-6 1e-6 1e-6"/>
        <joint name="f2_spread" type="hinge" axis="0 0 -1" range="-0.8 0.8"/>
        <body name="f2_prox" gravcomp="1">
          <joint name="f2_prox" type="hinge" axis="0 1 0" range="-1.0 2.4"/>
          <geom name="f2_prox" type="capsule" fromto="0 0 0 0 0 -${prox_len}" size="$finger_radius" rgba="0.7 0.7 0.75 1"/>
          <body name="f2_dist" pos="0 0 -${prox_len}" gravcomp="1">
            <joint name="f2_dist" type="hinge" axis="0 1 0" range="-0.5 2.0"/>
            <geom name="f2_dist" type="capsule" fromto="0 0 0 0 0 -${dist_len}" size="$finger_radius" rgba="0.7 0.7 0.75 1"/>
            <site name="f2_tip" pos="0 0 -${dist_len}" size="0.004"/>
          </body>
        </body>
      </body>
      <body name="f3_prox" pos="$mount_radius 0 -0.015" gravcomp="1">
        <joint name="f3_prox" type="hinge" axis="0 1 0" range="-1.0 2.4"/>
        <geom name="f3_prox" type="capsule" fromto="0 0 0 0 0 -${prox_len}" size="$finger_radius" rgba="0.7 0.7 0.75 1"/>
        <body name="f3_dist" pos="0 0 -${prox_len}" gravcomp="1">
          <joint name="f3_dist" type="hinge" axis="0 1 0" range="-0.5 2.0"/>
          <geom name="f3_dist" type="capsule" fromto="0 0 0 0 0 -${dist_len}" size="$finger_radius" rgba="0.7 0.7 0.75 1"/>
          <site name="f3_tip" pos="0 0 -${dist_len}" size="0.004"/>
        </body>
      </body>
    </body>

    <!-- the cylinder: body frame at the centre of its base (on the table when upright); the
         centre of mass alpha = (Cx, Cy, Cz) is given in that frame, Cz in [0, length] -->
    <body name="object">
      <freejoint name="object"/>
      <inertial pos="$com_x $com_y $com_z" mass="$mass" diaginertia="$ixx $ixx $izz"/>
      <geom name="object" type="cylinder" pos="0 0 $half_length" size="$radius $half_length" contype="1" conaffinity="3"
            friction="$table_friction 0.005 0.0001" rgba="0.2 0.4 0.8 1"/>
    </body>
  </worldbody>

  <actuator>
    <!-- position servos: ctrl is the desired configuration; forces are limited -->
    <position name="palm_x" joint="palm_x" kp="$kp_slide" dampratio="1" forcerange="-${f_slide} $f_slide" ctrlrange="-0.3 0.5"/>
    <position name="palm_y" joint="palm_y" kp="$kp_slide" dampratio="1" forcerange="-${f_slide} $f_slide" ctrlrange="-0.3 0.3"/>
    <position name="palm_z" joint="palm_z" kp="$kp_slide" dampratio="1" forcerange="-${f_slide} $f_slide" ctrlrange="0.0 0.5"/>
    <position name="palm_yaw" joint="palm_yaw" kp="$kp_wrist" dampratio="1" forcerange="-${f_wrist} $f_wrist" ctrlrange="-3.2 3.2"/>
    <position name="palm_pitch" joint="palm_pitch" kp="$kp_wrist" dampratio="1" forcerange="-${f_wrist} $f_wrist" ctrlrange="-1.0 1.0"/>
    <position name="palm_roll" joint="palm_roll" kp="$kp_wrist" dampratio="1" forcerange="-${f_wrist} $f_wrist" ctrlrange="-1.0 1.0"/>
    <position name="f1_spread" joint="f1_spread" kp="$kp_finger" dampratio="1" forcerange="-${f_finger} $f_finger" ctrlrange="-0.8 0.8"/>
    <position name="f1_prox" joint="f1_prox" kp="$kp_finger" dampratio="1" forcerange="-${f_finger} $f_finger" ctrlrange="-1.0 2.4"/>
    <position name="f1_dist" joint="f1_dist" kp="$kp_finger" dampratio="1" forcerange="-${f_finger} $f_finger" ctrlrange="-0.5 2.0"/>
    <position name="f2_spread" joint="f2_spread" kp="$kp_finger" dampratio="1" forcerange="-${f_finger} $f_finger" ctrlrange="-0.8 0.8"/>
    <position name="f2_prox" joint="f2_prox" kp="$kp_finger" dampratio="1" forcerange="-${f_finger} $f_finger" ctrlrange="-1.0 2.4"/>
    <position name="f2_dist" joint="f2_dist" kp="$kp_finger" dampratio="1" forcerange="-${f_finger} $f_finger" ctrlrange="-0.5 2.0"/>
    <position name="f3_prox" joint="f3_prox" kp="$kp_finger" dampratio="1" forcerange="-${f_finger} $f_finger" ctrlrange="-1.0 2.4"/>
    <position name="f3_dist" joint="f3_dist" kp="$kp_finger" dampratio="1" forcerange="-${f_finger} $f_finger" ctrlrange="-0.5 2.0"/>
  </actuator>

  <sensor>
    <!-- per-step quantities the judge needs, returned by mujoco.rollout alongside the state -->
    <contact name="min_dist" data="dist" reduce="mindist" num="1"/>
    <contact name="hand_table" subtree1="palm" geom2="table" data="force" reduce="netforce" num="1"/>
    <actuatorfrc name="frc_f1_spread" actuator="f1_spread"/>
    <actuatorfrc name="frc_f1_prox" actuator="f1_prox"/>
    <actuatorfrc name="frc_f1_dist" actuator="f1_dist"/>
    <actuatorfrc name="frc_f2_spread" actuator="f2_spread"/>
    <actuatorfrc name="frc_f2_prox" actuator="f2_prox"/>
    <actuatorfrc name="frc_f2_dist" actuator="f2_dist"/>
    <actuatorfrc name="frc_f3_prox" actuator="f3_prox"/>
    <actuatorfrc name="frc_f3_dist" actuator="f3_dist"/>
  </sensor>
</mujoco>
