<!-- Inverted pendulum: a pole on a hinge (axis y, angle 0 = upright). The motor's 2 N m is well
     below the 4.9 N m that gravity exerts at horizontal, so swinging up needs energy pumping. -->
<mujoco model="pendulum">
  <option timestep="0.01" integrator="RK4"/>
  <visual>
    <global offwidth="64" offheight="64"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.45 0.6 0.8" rgb2="0.1 0.15 0.2" width="128" height="128"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.15 0.25 0.35" rgb2="0.25 0.35 0.45" width="128" height="128"/>
    <material name="grid" texture="grid" texrepeat="4 4" texuniform="true"/>
    <material name="pole" rgba="0.95 0.55 0.1 1"/>
    <material name="mass" rgba="0.9 0.2 0.15 1"/>
    <material name="pivot" rgba="0.2 0.2 0.2 1"/>
  </asset>
  <worldbody>
    <light name="top" pos="0 -1 3" dir="0 0.3 -1" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.9" material="grid" contype="0" conaffinity="0"/>
    <geom name="pivot" type="cylinder" fromto="0 0.05 0 0 -0.05 0" size="0.04" material="pivot" contype="0" conaffinity="0"/>
    <camera name="front" pos="0 -1.6 0" xyaxes="1 0 0 0 0 1" fovy="50"/>
    <body name="pole" pos="0 -0.06 0">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.05"/>
      <geom name="pole" type="capsule" fromto="0 0 0 0 0 0.5" size="0.045" mass="0.1" material="pole" contype="0" conaffinity="0"/>
      <geom name="mass" type="sphere" pos="0 0 0.5" size="0.09" mass="1" material="mass" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="hinge" gear="2" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
