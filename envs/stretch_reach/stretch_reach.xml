<!--
  stretch_reach.xml : reduced Hello Robot Stretch RE1 for the stretch-reach task (envs/stretch_reach).

  Written for this project from primitive geoms (boxes and spheres; no meshes, no contacts). The numbers
  below were read from MuJoCo Menagerie's hello_robot_stretch/stretch.xml (github.com/google-deepmind/
  mujoco_menagerie, Apache-2.0); nothing else of that file is used.

  Task frame = world frame: y along the telescoping arm (the robot's -y), z up, x lateral, origin on the
  mast axis. z = 0 is the tip height at Menagerie's lowest lift position, so the floor is at z = -0.0319.
  Menagerie body poses used (robot base frame, metres) and where they go here:
    mast   body link_mast      pos (-0.067, 0.135, 0.0284)      -> mast axis = task origin (x, y)
    head   body link_head      pos (-0.067, 0.135, 1.3584)      -> head block top, z 1.3265 task
    lift   body link_lift      pos (-0.104385, 0.135, 0.695), joint_lift range [-0.5, 0.6], damping 5,
                                                                   forcerange 56 N
    arm    link_arm_l3 pos (-0.2677, 0, 0) in link_lift, then l2/l1 (+0.013), l0 (-0.01375); 4 telescope
           joints of range [0, 0.13] each (0.52 total); link_wrist_yaw pos (0.083, -0.03075, 0) in l0
    tip    rubber_tip_left/right at the finger ends: composed with the chain above (mj_kinematics at all
           joints 0) the fingertip midpoint sits 0.4754 m from the mast along y, 0.1631 m below link_lift,
           and 0.0457 m to the side (x) of the mast axis; the fingertips are 0.026 m apart in x.
    camera link_head_pan pos (0.0061, 0, 1.3552), link_head_tilt pos (-0.0013, 0.02776, -0.05331),
           realsense pos (0.0406, 0.0053, 0.0307), camera_rgb pos (0, 0.015, 0); with head pan -1.601 rad
           and tilt -0.920 rad (inside Menagerie's ranges [-3.9, 1.5] and [-1.53, 0.79]) the optical centre
           is at task (-0.069, 0.1743, 1.25), looking at the workspace centre (-0.0457, 0.935, 0.25).
           Stretch's D435 is mounted in portrait; the image here is the upright view (as Stretch's
           software displays it), cropped to a 30 deg square field of view.
    masses lift: link_lift_8 + link_lift_9 (1.5 + 1.5) + link_arm_l4 0.168095 = 3.168 kg;
           arm:  l3..l0 (0.162893 + 0.157139 + 0.151382 + 0.28501) + gripper 0.142377 + slider 0.05
                 + fingers 2 x 0.0378216 + rubber tips 2 x 0.005 = 1.035 kg
    colours Menagerie materials Carbon_Fiber (arm), 3D_Print_Black / Generic_Black (body),
           Reflective_Metal (fingers), suction_rubber (tips), Pantone_Cool_Gray_4_U (base trim).
  Paper workspace (tip): y in [0.87, 1.0], z in [0, 0.5]. With the chain above, y = 0.4754 + extension, so
  the workspace needs extension [0.3946, 0.5246]: 4.6 mm past Menagerie's 0.52 total, accepted here;
  z in [0, 0.5] is lift joint [-0.5, 0.0] in Menagerie's terms.
  Here each slide joint's coordinate IS the task coordinate of the tip (lift = z, arm = y).

  Actuation (design choice, docs/stretch_reach.md): velocity servos, force = kv (ctrl - qdot), with kv set
  for a 0.25 s time constant on the moving mass (kv = m / 0.25), Menagerie's 56 N force limit, and the
  joints' damping folded into kv. implicitfast integrates kv implicitly, so a 0.1 s timestep is stable:
  10 substeps per 1 s control step. Gravity is compensated (gravcomp, as in Menagerie). The joint ranges are
  the workspace plus 1 cm; with the constraint solver off they are not enforced by the physics: the env clips
  velocity commands so that the tip stops inside the workspace (a software limit, as on the real robot).
-->
<mujoco model="stretch_reach">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.1" integrator="implicitfast" cone="pyramidal">
    <!-- no contacts and no constraint solver: the joint ranges document the robot's travel, the env's
         software limit keeps the tip inside the workspace; this halves MJX's compile time and step cost -->
    <flag contact="disable" constraint="disable"/>
  </option>
  <visual>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6" specular="0 0 0"/>
    <global offwidth="640" offheight="640"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0" mass="0"/>
  </default>

  <asset>
    <!-- mjx.ray needs at least one material; our renderer reads geom_rgba -->
    <material name="matte" specular="0" shininess="0"/>
  </asset>

  <worldbody>
    <!-- directional light from above and behind the camera: the analytic renderer uses the same direction -->
    <light name="sun" directional="true" pos="0 -1 3" dir="0.2 0.5 -1" diffuse="0.65 0.65 0.65" specular="0 0 0"
           castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.0319" size="4 4 0.1" rgba="0.62 0.60 0.56 1" material="matte"/>

    <!-- static robot: mobile base, mast, head (the base is welded: the task never drives the wheels) -->
    <geom name="base" type="box" pos="-0.067 0.135 0.058" size="0.17 0.17 0.09" rgba="0.114 0.114 0.114 1"
          material="matte"/>
    <geom name="base_trim" type="box" pos="-0.067 0.135 0.152" size="0.172 0.172 0.006"
          rgba="0.474 0.479 0.485 1" material="matte"/>
    <geom name="mast" type="box" pos="0 0 0.66" size="0.03 0.05 0.667" rgba="0.037 0.037 0.037 1" material="matte"/>
    <geom name="head" type="box" pos="-0.069 0.12 1.29" size="0.06 0.09 0.04" rgba="0.114 0.114 0.114 1"
          material="matte"/>
    <camera name="head_rgb" pos="-0.069 0.1743 1.25" xyaxes="0.9995 -0.0306 0 0.0244 0.7954 0.6056" fovy="30"/>
    <!-- side view for pictures and videos only (not an observation) -->
    <camera name="side" pos="2.59 0.5 0.86" xyaxes="0 1 0 -0.0995 0 0.995" fovy="45"/>

    <!-- lift carriage: joint coordinate = tip z; the carriage rides 0.1631 m above the tip -->
    <body name="lift" pos="0 0 0.1631" gravcomp="1">
      <joint name="lift" type="slide" axis="0 0 1" range="-0.01 0.51" armature="0"/>
      <inertial pos="0.0374 0.1 0" mass="3.168" diaginertia="0.02 0.02 0.02"/>
      <geom name="carriage" type="box" pos="0 0 0" size="0.05 0.075 0.07" rgba="0.114 0.114 0.114 1"
            material="matte"/>
      <!-- outer arm segment (link_arm_l4), fixed to the carriage -->
      <geom name="arm_outer" type="box" pos="0.0374 0.165 0" size="0.019 0.11 0.018" rgba="0.061 0.061 0.061 1"
            material="matte"/>

      <!-- telescoping arm + wrist + gripper: joint coordinate = tip y; body origin = fingertip midpoint -->
      <body name="arm" pos="-0.0457 0 -0.1631" gravcomp="1">
        <joint name="arm" type="slide" axis="0 1 0" range="0.86 1.01" armature="0"/>
        <inertial pos="0.04 -0.3 0.12" mass="1.035" diaginertia="0.01 0.01 0.01"/>
        <site name="tip" pos="0 0 0" size="0.006" rgba="1 1 0 1"/>
        <!-- inner telescope segments (l3..l0) end 0.1954 m behind the tip (y), 0.1631 m above it -->
        <geom name="arm_inner" type="box" pos="0.0831 -0.42 0.1631" size="0.016 0.225 0.015"
              rgba="0.085 0.085 0.085 1" material="matte"/>
        <!-- wrist yaw block: 0.083 m across from the arm line to the gripper plane -->
        <geom name="wrist" type="box" pos="0.0415 -0.1954 0.1525" size="0.055 0.018 0.02"
              rgba="0.037 0.037 0.037 1" material="matte"/>
        <!-- gripper body and fingers, leaning 34 deg below horizontal from the wrist to the tips -->
        <geom name="gripper" type="box" pos="0 -0.1330 0.0900" euler="-0.5951 0 0" size="0.03 0.05 0.022"
              rgba="0.114 0.114 0.114 1" material="matte"/>
        <geom name="finger_l" type="box" pos="0.013 -0.045 0.0305" euler="-0.5951 0 0" size="0.004 0.05 0.006"
              rgba="0.8 0.8 0.8 1" material="matte"/>
        <geom name="finger_r" type="box" pos="-0.013 -0.045 0.0305" euler="-0.5951 0 0" size="0.004 0.05 0.006"
              rgba="0.8 0.8 0.8 1" material="matte"/>
        <geom name="tip_l" type="sphere" pos="0.013 0 0" size="0.011" rgba="0.251 0.251 0.251 1" material="matte"/>
        <geom name="tip_r" type="sphere" pos="-0.013 0 0" size="0.011" rgba="0.251 0.251 0.251 1" material="matte"/>
      </body>
    </body>

    <!-- target object (10 cm wide in x, wider than the 6 cm gripper, so it stays visible beside the gripper
         when the tip hovers over it) on a thin stand; mocap: its pose is per-episode data. Body origin = object top
         surface; the target point is 2 cm above it. The stand reaches below the floor, which hides the rest. -->
    <body name="object" mocap="true" pos="-0.0457 0.935 0.3">
      <site name="target" pos="0 0 0.02" size="0.005" rgba="0 1 0 1"/>
      <geom name="object" type="box" pos="0 0 -0.03" size="0.05 0.03 0.03" rgba="0.85 0.18 0.12 1"
            material="matte"/>
      <geom name="stand" type="box" pos="0 0 -0.61" size="0.008 0.008 0.55" rgba="0.75 0.75 0.72 1"
            material="matte"/>
    </body>
  </worldbody>

  <actuator>
    <velocity name="arm" joint="arm" kv="4.14" ctrlrange="-0.05 0.05" forcerange="-56 56"/>
    <velocity name="lift" joint="lift" kv="16.81" ctrlrange="-0.1 0.1" forcerange="-56 56"/>
  </actuator>
</mujoco>
