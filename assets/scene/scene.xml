<!--
  The exolift scene: floor, lights, sky and simulation options. sim/scene.py attaches the human
  (prefix human/), the exoskeleton (prefix exo/) and the boxes, picks a floor material and adds
  the optional table and clutter.

  Physics: 1 ms steps (the SEA torque loop runs at 1 kHz inside the physics loop), implicitfast
  integration. Rendering: 1024 shadow map and no multisampling keep CPU (llvmpipe) rendering fast
  (about 5x the default's frame rate, see ../../README.md).
-->
<mujoco model="exolift_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" cone="elliptic" impratio="1"/>
  <statistic center="1.2 0 0.9" extent="2.5"/>
  <visual>
    <quality shadowsize="1024" offsamples="0"/>
    <global offwidth="1280" offheight="960" azimuth="135" elevation="-15"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/>
    <map znear="0.01" zfar="50" shadowclip="3"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.65 0.78" rgb2="0.95 0.96 0.98"
             width="256" height="256"/>
    <texture name="floor_checker" type="2d" builtin="checker" rgb1="0.62 0.62 0.60" rgb2="0.52 0.52 0.50"
             width="512" height="512"/>
    <texture name="floor_concrete" type="2d" builtin="flat" rgb1="0.58 0.57 0.55" rgb2="0.45 0.45 0.44"
             mark="random" random="0.25" markrgb="0.40 0.40 0.39" width="512" height="512"/>
    <texture name="floor_tiles" type="2d" builtin="checker" mark="edge" rgb1="0.80 0.78 0.72"
             rgb2="0.80 0.78 0.72" markrgb="0.55 0.53 0.50" width="512" height="512"/>
    <texture name="floor_wood" type="2d" builtin="gradient" rgb1="0.62 0.45 0.30" rgb2="0.50 0.35 0.22"
             width="512" height="512"/>
    <material name="floor_checker" texture="floor_checker" texrepeat="8 8" reflectance="0.05"/>
    <material name="floor_concrete" texture="floor_concrete" texrepeat="4 4"/>
    <material name="floor_tiles" texture="floor_tiles" texrepeat="12 12" reflectance="0.1"/>
    <material name="floor_wood" texture="floor_wood" texrepeat="20 2"/>
    <material name="table" rgba="0.55 0.42 0.30 1"/>
    <material name="clutter" rgba="0.5 0.5 0.55 1"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 6" dir="-0.3 0.2 -1" diffuse="0.7 0.7 0.7"
           specular="0.2 0.2 0.2" castshadow="true"/>
    <light name="fill" pos="3 -3 4" dir="-0.5 0.5 -0.7" diffuse="0.25 0.25 0.25" castshadow="false"/>
    <!-- size[2] of a plane is its render grid's spacing only (MuJoCo XML reference, geom/size:
         "the spacing between the grid subdivisions of the plane for rendering purposes"; no
         effect on contacts). At 5 cm the 24 m floor was ~230 k quads and half of every frame
         of the hip cameras on llvmpipe; at 0.5 m the camera frames differ in 1 of 10^4 pixels
         by one grey level and the ToF depth by 1e-5 m (benchmarks/README.md, perception). -->
    <geom name="floor" type="plane" size="12 12 0.5" material="floor_checker" condim="3"
          friction="1.0 0.02 0.002" contype="1" conaffinity="3" group="0"/>
  </worldbody>
</mujoco>
