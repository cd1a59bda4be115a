<!--
  exolift back-support exoskeleton with a differential series elastic actuator (D-SEA).

  Drawn for de Leva's reference male (stature 1.741 m) in the frame of the human pelvis
  (origin at the midpoint of the hip joint centres, x forward, y left, z up); sim/exo.py scales
  every position with the subject's stature (the device's straps and frame are adjustable; its
  masses do not change) and applies the hip-axis misalignment. Coupling to the human (soft
  equality constraints between named sites) and the D-SEA tendon are added when the exoskeleton
  is composed onto a human (sim/scene.py), because they name bodies of both models.

  Joints (angles zero when standing upright):
    trunk_hinge   back frame about the exoskeleton hip axis, relative to the belt (flexion +)
    back_slide    back plate along the frame (passive, takes up L5/S1-vs-hip-axis mismatch)
    motor         gearbox output of the motor, relative to the back frame (extension +)
    hip_l, hip_r  thigh links relative to the back frame (extension +)
    abduction_*   passive thigh-link abduction;  cuff_slide_*  passive cuff slide along the thigh
  See assets/exo/README.md for masses, inertias and the source of every number.
-->
<mujoco model="exolift_exo">
  <compiler angle="radian" autolimits="true"/>
  <asset>
    <material name="exo_frame" rgba="0.15 0.15 0.17 1" specular="0.6" shininess="0.6"/>
    <material name="exo_accent" rgba="0.95 0.45 0.05 1" specular="0.5"/>
    <material name="exo_pad" rgba="0.35 0.35 0.38 1"/>
  </asset>
  <default>
    <default class="exo">
      <geom contype="0" conaffinity="0" group="2" density="0" material="exo_frame"/>
      <joint damping="0.05" armature="0.0005"/>
      <site group="4" size="0.01" rgba="0.9 0.9 0.1 1"/>
    </default>
  </default>
  <worldbody>
    <body name="belt" childclass="exo">
      <freejoint name="belt_free"/>
      <!-- belt, buckle and the two hip housings' brackets: 1.6 kg -->
      <inertial pos="-0.05 0 0.07" mass="1.6" diaginertia="0.018 0.010 0.024"/>
      <geom name="belt_back" type="box" pos="-0.125 0 0.08" size="0.012 0.13 0.035" material="exo_pad"/>
      <geom name="belt_left" type="box" pos="-0.03 0.155 0.07" size="0.095 0.01 0.03" material="exo_pad"/>
      <geom name="belt_right" type="box" pos="-0.03 -0.155 0.07" size="0.095 0.01 0.03" material="exo_pad"/>
      <geom name="belt_front" type="box" pos="0.09 0 0.08" size="0.01 0.12 0.02" material="exo_pad"/>
      <site name="belt_anchor" pos="-0.06 0 0.10"/>
      <body name="camera_mount" pos="0.045 -0.185 0.02">
        <!-- RGB camera and ToF sensor at the right hip: 0.1 kg with their bracket -->
        <inertial pos="0 0 0" mass="0.1" diaginertia="5e-5 5e-5 5e-5"/>
        <geom name="camera_housing" type="box" size="0.015 0.025 0.02" material="exo_accent"/>
        <geom name="camera_lens" type="cylinder" pos="0.016 0 0.008" zaxis="1 0 0" size="0.006 0.003"/>
        <geom name="tof_lens" type="cylinder" pos="0.016 0 -0.008" zaxis="1 0 0" size="0.006 0.003"/>
        <!-- looking forward, pitched 15 deg down: xyaxes = (0,-1,0), (sin15, 0, cos15) -->
        <camera name="hip_rgb" pos="0.02 0 0.008" xyaxes="0 -1 0 0.258819 0 0.965926" fovy="41"
                resolution="4608 2592"/>
        <camera name="hip_tof" pos="0.02 0 -0.008" xyaxes="0 -1 0 0.258819 0 0.965926" fovy="45.6"
                resolution="240 180"/>
      </body>
      <body name="trunk_frame">
        <joint name="trunk_hinge" type="hinge" axis="0 1 0" range="-0.6 2.2"/>
        <!-- back frame, D-SEA housing, motor stator and electronics: 1.4 kg -->
        <inertial pos="-0.13 0 0.17" mass="1.4" diaginertia="0.035 0.030 0.012"/>
        <geom name="housing_left" type="cylinder" pos="0 0.165 0" zaxis="0 1 0" size="0.05 0.022" material="exo_accent"/>
        <geom name="housing_right" type="cylinder" pos="0 -0.165 0" zaxis="0 1 0" size="0.05 0.022" material="exo_accent"/>
        <geom name="strut_left" type="capsule" fromto="0 0.165 0 -0.14 0.12 0.14" size="0.014"/>
        <geom name="strut_right" type="capsule" fromto="0 -0.165 0 -0.14 -0.12 0.14" size="0.014"/>
        <geom name="crossbar" type="capsule" fromto="-0.14 0.12 0.14 -0.14 -0.12 0.14" size="0.014"/>
        <geom name="spine_bar" type="capsule" fromto="-0.14 0 0.14 -0.155 0 0.44" size="0.015"/>
        <geom name="dsea_housing" type="box" pos="-0.15 0 0.14" size="0.025 0.06 0.045" material="exo_accent"/>
        <body name="back_plate" pos="-0.15 0 0.4812">
          <joint name="back_slide" type="slide" axis="0 0 1" range="-0.12 0.12" damping="2"/>
          <inertial pos="0 0 0" mass="0.4" diaginertia="0.0012 0.0008 0.0012"/>
          <geom name="back_plate" type="box" size="0.012 0.10 0.08" material="exo_pad"/>
          <site name="chest_anchor" pos="0.03 0 0"/>
          <site name="imu" pos="-0.015 0 0"/>
        </body>
        <body name="motor_rotor" pos="-0.15 0 0.14">
          <joint name="motor" type="hinge" axis="0 1 0" damping="0" armature="0.0518"/>
          <inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
          <geom name="rotor_mark" type="box" pos="-0.03 0 0" size="0.004 0.03 0.012" material="exo_accent"/>
        </body>
        <body name="thigh_link_l" pos="0 0.165 0">
          <joint name="hip_l" type="hinge" axis="0 1 0" range="-2.4 0.6"/>
          <joint name="abduction_l" type="hinge" axis="1 0 0" range="-0.6 0.6" damping="0.5"/>
          <inertial pos="0 0.01 -0.11" mass="0.45" diaginertia="0.0025 0.0025 0.0003"/>
          <geom name="thigh_bar_l" type="capsule" fromto="0 0.01 -0.03 0 0.01 -0.20" size="0.013"/>
          <body name="cuff_l" pos="0 0 -0.22">
            <joint name="cuff_slide_l" type="slide" axis="0 0 1" range="-0.08 0.08" damping="2"/>
            <inertial pos="0.05 -0.05 0" mass="0.15" diaginertia="0.0003 0.0003 0.0003"/>
            <geom name="cuff_side_l" type="box" pos="0.035 0.0 0" size="0.04 0.008 0.035" material="exo_pad"/>
            <geom name="cuff_front_l" type="box" pos="0.083 -0.08 0" size="0.008 0.075 0.035" material="exo_pad"/>
            <site name="cuff_anchor_l" pos="0.075 -0.08 0"/>
          </body>
        </body>
        <body name="thigh_link_r" pos="0 -0.165 0">
          <joint name="hip_r" type="hinge" axis="0 1 0" range="-2.4 0.6"/>
          <joint name="abduction_r" type="hinge" axis="-1 0 0" range="-0.6 0.6" damping="0.5"/>
          <inertial pos="0 -0.01 -0.11" mass="0.45" diaginertia="0.0025 0.0025 0.0003"/>
          <geom name="thigh_bar_r" type="capsule" fromto="0 -0.01 -0.03 0 -0.01 -0.20" size="0.013"/>
          <body name="cuff_r" pos="0 0 -0.22">
            <joint name="cuff_slide_r" type="slide" axis="0 0 1" range="-0.08 0.08" damping="2"/>
            <inertial pos="0.05 0.05 0" mass="0.15" diaginertia="0.0003 0.0003 0.0003"/>
            <geom name="cuff_side_r" type="box" pos="0.035 0.0 0" size="0.04 0.008 0.035" material="exo_pad"/>
            <geom name="cuff_front_r" type="box" pos="0.083 0.08 0" size="0.008 0.075 0.035" material="exo_pad"/>
            <site name="cuff_anchor_r" pos="0.075 0.08 0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <tendon>
    <!-- The D-SEA: spring deflection = motor output angle minus the mean of the two hip angles;
         spring torque = stiffness * deflection, split equally over both hips. Opposite swing of
         the thighs leaves the deflection unchanged (the differential). -->
    <fixed name="sea" stiffness="300" springlength="0" damping="0.3">
      <joint joint="motor" coef="1"/>
      <joint joint="hip_l" coef="-0.5"/>
      <joint joint="hip_r" coef="-0.5"/>
    </fixed>
  </tendon>
  <actuator>
    <!-- Motor current (A) -> gearbox output torque (Nm): gear = Kt * N = 0.1 Nm/A * 36. The motor
         constants (gear, current limit, rotor armature) are set from sim/exo.py's constants when
         the device is fitted to a subject; the values here match them. -->
    <motor name="motor" joint="motor" gear="3.6" ctrlrange="-12 12"/>
    <!-- Ideal hip torque source between back frame and thigh links (Nm, extension +); unused
         (zero) unless the SEA is ablated -->
    <motor name="ideal_hip_l" joint="hip_l" gear="1" ctrlrange="-60 60"/>
    <motor name="ideal_hip_r" joint="hip_r" gear="1" ctrlrange="-60 60"/>
  </actuator>
  <sensor>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_accel" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <jointpos name="motor_angle" joint="motor"/>
    <jointvel name="motor_velocity" joint="motor"/>
    <jointpos name="hip_angle_l" joint="hip_l"/>
    <jointpos name="hip_angle_r" joint="hip_r"/>
    <tendonpos name="sea_deflection" tendon="sea"/>
    <actuatorfrc name="motor_torque" actuator="motor"/>
  </sensor>
</mujoco>
