<!-- Planar ball in cup: a cup on two slide joints (x, z) with gravity compensation and two
     motors; a ball on two slide joints, tied to the cup's bottom by a string (a spatial tendon
     that only limits the distance). Ball and cup collide. -->
<mujoco model="ball_in_cup">
  <option timestep="0.005"/>
  <visual>
    <global offwidth="64" offheight="64"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.45 0.6 0.8" rgb2="0.1 0.15 0.2" width="128" height="128"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.26 0.36 0.46" width="128" height="128"/>
    <material name="grid" texture="grid" texrepeat="2 2" texuniform="true"/>
    <material name="cup" rgba="0.2 0.45 0.85 1"/>
    <material name="ball" rgba="0.95 0.55 0.1 1"/>
  </asset>
  <worldbody>
    <light name="front" pos="0 -2 2" dir="0 1 -1" castshadow="false"/>
    <geom name="backdrop" type="plane" size="2 2 0.1" pos="0 0.3 0" zaxis="0 -1 0" material="grid" contype="0" conaffinity="0"/>
    <camera name="front" pos="0 -1.25 -0.1" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <body name="cup" pos="0 0 0" gravcomp="1">
      <joint name="cup_x" type="slide" axis="1 0 0" limited="true" range="-0.2 0.2" damping="1"/>
      <joint name="cup_z" type="slide" axis="0 0 1" limited="true" range="-0.2 0.2" damping="1"/>
      <geom name="cup_bottom" type="capsule" fromto="-0.11 0 -0.06 0.11 0 -0.06" size="0.02" mass="0.3" material="cup"/>
      <geom name="cup_left" type="capsule" fromto="-0.12 0 -0.06 -0.13 0 0.08" size="0.02" mass="0.1" material="cup"/>
      <geom name="cup_right" type="capsule" fromto="0.12 0 -0.06 0.13 0 0.08" size="0.02" mass="0.1" material="cup"/>
      <site name="anchor" pos="0 0 -0.08" size="0.01" group="3"/>
    </body>
    <body name="ball" pos="0 0 0">
      <joint name="ball_x" type="slide" axis="1 0 0"/>
      <joint name="ball_z" type="slide" axis="0 0 1"/>
      <geom name="ball" type="sphere" size="0.04" mass="0.05" material="ball"/>
      <site name="knot" pos="0 0 0" size="0.01" group="3"/>
    </body>
  </worldbody>
  <tendon>
    <spatial name="string" limited="true" range="0 0.25" width="0.004" rgba="0.1 0.1 0.1 1">
      <site site="anchor"/>
      <site site="knot"/>
    </spatial>
  </tendon>
  <actuator>
    <motor name="cup_x" joint="cup_x" gear="3" ctrllimited="true" ctrlrange="-1 1"/>
    <motor name="cup_z" joint="cup_z" gear="3" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
