<!--
  cpgevo kid-size humanoid (about 0.51 m, 3.1 kg), modelled on the ROBOTIS OP3.
  Numbers and their sources: assets/README.md. Frames, joint names, axes and
  signs: docs/conventions.md (x forward, y left, z up; both legs use the same
  axes). Every body frame is aligned with the world at qpos = 0 (no body quats)
  and every joint sits at its body's origin, so the kinematic chain is the list
  of body offsets plus joint axes. Only the two foot boxes collide, and only
  with the floor: floor contype=1 conaffinity=0, feet contype=0 conaffinity=1,
  everything else 0/0.
-->
<mujoco model="cpgevo_humanoid">
  <compiler angle="radian" autolimits="true"/>
  <!-- The physics cpgevo.humanoid runs (docs/humanoid.md): CG with a sparse
       mass matrix is the LAPACK-free MJX path; 10 / 4 iterations keep MJX
       within 0.4 mm of a converged 1 ms MuJoCo C run over 3 s. -->
  <option timestep="0.005" integrator="Euler" solver="CG" iterations="10"
          ls_iterations="4" jacobian="sparse" cone="pyramidal">
    <flag eulerdamp="enable"/>
  </option>

  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.25 0.3 0.35" rgb2="0.35 0.4 0.45"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
    <material name="shell" rgba="0.85 0.85 0.88 1"/>
    <material name="servo" rgba="0.15 0.15 0.15 1"/>
    <material name="sole" rgba="0.6 0.2 0.2 1"/>
  </asset>

  <default>
    <joint type="hinge" damping="1.084" armature="0.045"/>
    <geom contype="0" conaffinity="0" mass="0" material="shell"/>
    <!-- kp, forcerange: see README; inheritrange copies the joint range to
         ctrlrange so the limits are written once. -->
    <position kp="21.1" forcerange="-4.1 4.1" inheritrange="1"/>
    <default class="foot">
      <geom type="box" contype="0" conaffinity="1" condim="3" friction="1.0 0.005 0.0001"
            size="0.064 0.036 0.004" material="sole"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid"
          contype="1" conaffinity="0" condim="3" friction="1.0 0.005 0.0001"/>

    <body name="torso" pos="0 0 0.27915">
      <freejoint name="root"/>
      <!-- trunk + head (OP3 body_link, head_pan_link, head_tilt_link lumped) -->
      <inertial pos="-0.0125 0 0.078" mass="1.497" diaginertia="0.0055 0.0050 0.0032"/>
      <geom name="trunk" type="box" pos="-0.01 0 0.07" size="0.05 0.07 0.065"/>
      <geom name="head" type="box" pos="0.005 0 0.19" size="0.04 0.045 0.035"/>
      <site name="imu" pos="0 0 0.05" size="0.01"/>
      <camera name="track" mode="trackcom" pos="0.9 -0.9 0.3" xyaxes="1 1 0 -0.2 0.2 1"/>

      <body name="l_shoulder_pitch_link" pos="0 0.06 0.111">
        <inertial pos="0 0.008 0" mass="0.01176" diaginertia="4.2e-6 3.6e-6 1.7e-6"/>
        <joint name="l_shoulder_pitch" axis="0 -1 0" range="-1.65 1.65"/>
        <body name="l_shoulder_roll_link" pos="0 0.028 0">
          <inertial pos="0 0 -0.067" mass="0.21885" diaginertia="1.2e-3 1.2e-3 4.0e-5"/>
          <joint name="l_shoulder_roll" axis="1 0 0" range="-1.65 1.65"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.018" material="servo"/>
        </body>
      </body>
      <body name="r_shoulder_pitch_link" pos="0 -0.06 0.111">
        <inertial pos="0 -0.008 0" mass="0.01176" diaginertia="4.2e-6 3.6e-6 1.7e-6"/>
        <joint name="r_shoulder_pitch" axis="0 -1 0" range="-1.65 1.65"/>
        <body name="r_shoulder_roll_link" pos="0 -0.028 0">
          <inertial pos="0 0 -0.067" mass="0.21885" diaginertia="1.2e-3 1.2e-3 4.0e-5"/>
          <joint name="r_shoulder_roll" axis="1 0 0" range="-1.65 1.65"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.018" material="servo"/>
        </body>
      </body>

      <!-- left leg -->
      <body name="l_hip_yaw_link" pos="0 0.035 0">
        <inertial pos="-0.0016 0 -0.0077" mass="0.01181" diaginertia="4.3e-6 4.1e-6 1.5e-6"/>
        <joint name="l_hip_yaw" axis="0 0 1" range="-0.8 0.8"/>
        <body name="l_hip_roll_link" pos="0 0 -0.0285">
          <inertial pos="0.0039 0 -0.0121" mass="0.17886" diaginertia="1.25e-4 1.09e-4 4.7e-5"/>
          <joint name="l_hip_roll" axis="1 0 0" range="-0.9 0.9"/>
          <geom type="box" pos="0 0 -0.005" size="0.025 0.02 0.02" material="servo"/>
          <body name="l_hip_pitch_link" pos="0 0 0">
            <inertial pos="0.0006 0 -0.0841" mass="0.11543" diaginertia="1.05e-4 9.6e-5 2.5e-5"/>
            <joint name="l_hip_pitch" axis="0 -1 0" range="-1.65 1.65"/>
            <geom type="capsule" fromto="0 0 -0.01 0 0 -0.1" size="0.02"/>
            <body name="l_knee_link" pos="0 0 -0.11015">
              <inertial pos="0 0 -0.055" mass="0.04015" diaginertia="3.7e-5 2.8e-5 1.5e-5"/>
              <joint name="l_knee" axis="0 -1 0" range="-1.65 0.05"/>
              <geom type="capsule" fromto="0 0 -0.01 0 0 -0.1" size="0.018"/>
              <body name="l_ankle_pitch_link" pos="0 0 -0.11">
                <inertial pos="-0.0039 0 0.0121" mass="0.17886" diaginertia="1.25e-4 1.09e-4 4.7e-5"/>
                <joint name="l_ankle_pitch" axis="0 -1 0" range="-1.7 3.2"/>
                <geom type="box" pos="0 0 0.005" size="0.025 0.02 0.02" material="servo"/>
                <body name="l_ankle_roll_link" pos="0 0 0">
                  <inertial pos="0.0237 0.0104 -0.0276" mass="0.06934" diaginertia="4.0e-5 1.16e-4 7.9e-5"/>
                  <joint name="l_ankle_roll" axis="1 0 0" range="-0.9 0.9"/>
                  <geom name="l_foot" class="foot" pos="0.024 0.013 -0.0265"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- right leg: mirror image of the left under y -> -y, same joint axes -->
      <body name="r_hip_yaw_link" pos="0 -0.035 0">
        <inertial pos="-0.0016 0 -0.0077" mass="0.01181" diaginertia="4.3e-6 4.1e-6 1.5e-6"/>
        <joint name="r_hip_yaw" axis="0 0 1" range="-0.8 0.8"/>
        <body name="r_hip_roll_link" pos="0 0 -0.0285">
          <inertial pos="0.0039 0 -0.0121" mass="0.17886" diaginertia="1.25e-4 1.09e-4 4.7e-5"/>
          <joint name="r_hip_roll" axis="1 0 0" range="-0.9 0.9"/>
          <geom type="box" pos="0 0 -0.005" size="0.025 0.02 0.02" material="servo"/>
          <body name="r_hip_pitch_link" pos="0 0 0">
            <inertial pos="0.0006 0 -0.0841" mass="0.11543" diaginertia="1.05e-4 9.6e-5 2.5e-5"/>
            <joint name="r_hip_pitch" axis="0 -1 0" range="-1.65 1.65"/>
            <geom type="capsule" fromto="0 0 -0.01 0 0 -0.1" size="0.02"/>
            <body name="r_knee_link" pos="0 0 -0.11015">
              <inertial pos="0 0 -0.055" mass="0.04015" diaginertia="3.7e-5 2.8e-5 1.5e-5"/>
              <joint name="r_knee" axis="0 -1 0" range="-1.65 0.05"/>
              <geom type="capsule" fromto="0 0 -0.01 0 0 -0.1" size="0.018"/>
              <body name="r_ankle_pitch_link" pos="0 0 -0.11">
                <inertial pos="-0.0039 0 0.0121" mass="0.17886" diaginertia="1.25e-4 1.09e-4 4.7e-5"/>
                <joint name="r_ankle_pitch" axis="0 -1 0" range="-1.7 3.2"/>
                <geom type="box" pos="0 0 0.005" size="0.025 0.02 0.02" material="servo"/>
                <body name="r_ankle_roll_link" pos="0 0 0">
                  <inertial pos="0.0237 -0.0104 -0.0276" mass="0.06934" diaginertia="4.0e-5 1.16e-4 7.9e-5"/>
                  <joint name="r_ankle_roll" axis="1 0 0" range="-0.9 0.9"/>
                  <geom name="r_foot" class="foot" pos="0.024 -0.013 -0.0265"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="l_hip_yaw" joint="l_hip_yaw"/>
    <position name="l_hip_roll" joint="l_hip_roll"/>
    <position name="l_hip_pitch" joint="l_hip_pitch"/>
    <position name="l_knee" joint="l_knee"/>
    <position name="l_ankle_pitch" joint="l_ankle_pitch"/>
    <position name="l_ankle_roll" joint="l_ankle_roll"/>
    <position name="r_hip_yaw" joint="r_hip_yaw"/>
    <position name="r_hip_roll" joint="r_hip_roll"/>
    <position name="r_hip_pitch" joint="r_hip_pitch"/>
    <position name="r_knee" joint="r_knee"/>
    <position name="r_ankle_pitch" joint="r_ankle_pitch"/>
    <position name="r_ankle_roll" joint="r_ankle_roll"/>
    <position name="l_shoulder_pitch" joint="l_shoulder_pitch"/>
    <position name="l_shoulder_roll" joint="l_shoulder_roll"/>
    <position name="r_shoulder_pitch" joint="r_shoulder_pitch"/>
    <position name="r_shoulder_roll" joint="r_shoulder_roll"/>
  </actuator>

  <sensor>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_accel" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
  </sensor>

  <keyframe>
    <key name="stand" qpos="0 0 0.27915 1 0 0 0  0 0 0 0  0 0 0 0 0 0  0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
