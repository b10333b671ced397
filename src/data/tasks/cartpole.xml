<!-- Cart-pole: a cart on a limited rail (slider, x), a passive pole (hinge, angle 0 = upright),
     a force on the cart. Camera "moving" stays in place and turns to keep the cart in view;
     camera "static" sees the whole rail. -->
<mujoco model="cartpole">
  <option timestep="0.01" integrator="RK4"/>
  <visual>
    <global offwidth="64" offheight="64"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.45 0.6 0.8" rgb2="0.1 0.15 0.2" width="128" height="128"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.15 0.25 0.35" rgb2="0.3 0.4 0.5" width="128" height="128"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
    <material name="rail" rgba="0.3 0.3 0.3 1"/>
    <material name="cart" rgba="0.92 0.92 0.92 1"/>
    <material name="pole" rgba="0.95 0.55 0.1 1"/>
    <material name="marker" rgba="0.85 0.85 0.2 1"/>
  </asset>
  <worldbody>
    <light name="top" pos="0 -2 5" dir="0 0.3 -1" castshadow="false"/>
    <geom name="floor" type="plane" size="6 6 0.1" pos="0 0 0" material="grid" contype="0" conaffinity="0"/>
    <geom name="rail" type="capsule" fromto="-2.1 0.12 1.2 2.1 0.12 1.2" size="0.025" material="rail" contype="0" conaffinity="0"/>
    <geom name="centre" type="box" pos="0 0.15 1.2" size="0.02 0.01 0.12" material="marker" contype="0" conaffinity="0"/>
    <geom name="stop_left" type="box" pos="-2.05 0.12 1.2" size="0.04 0.04 0.12" material="rail" contype="0" conaffinity="0"/>
    <geom name="stop_right" type="box" pos="2.05 0.12 1.2" size="0.04 0.04 0.12" material="rail" contype="0" conaffinity="0"/>
    <camera name="static" pos="0 -7.2 1.2" xyaxes="1 0 0 0 0 1" fovy="48"/>
    <camera name="moving" pos="0 -2.8 1.2" mode="targetbody" target="cart" fovy="48"/>
    <body name="cart" pos="0 0 1.2">
      <joint name="slider" type="slide" axis="1 0 0" limited="true" range="-1.8 1.8" damping="0.2"/>
      <geom name="cart" type="box" size="0.25 0.1 0.14" mass="1" material="cart" contype="0" conaffinity="0"/>
      <body name="pole" pos="0 -0.14 0">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="0.005"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 1" size="0.1" mass="0.1" material="pole" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="force" joint="slider" gear="10" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
