<!--
  Franka Emika Panda, written for xsys_jax from the modified (Craig) Denavit-Hartenberg table of
  Franka's documentation (the paper's Table III) and Franka's published joint limits.

  Body i is D-H frame {i}. Its placement in frame {i-1} at theta_i = 0 is
      RotX(alpha_{i-1}) * TransX(a_{i-1}) * TransZ(d_i)
  so  pos = (a_{i-1}, -sin(alpha_{i-1}) d_i, cos(alpha_{i-1}) d_i)  and  the rotation is alpha_{i-1}
  about x. Each joint is a hinge about the body's own z axis through its origin, so qpos_i = theta_i.

      joint   a_{i-1} (m)   d_i (m)   alpha_{i-1} (rad)
        1       0            0.333      0
        2       0            0         -pi/2
        3       0            0.316      pi/2
        4       0.0825       0          pi/2
        5      -0.0825       0.384     -pi/2
        6       0            0          pi/2
        7       0.088        0          pi/2
     flange     0            0.107      0

  Joint ranges (rad) and velocity limits (rad/s) are Franka's published Panda limits; the velocity,
  acceleration and jerk limits are stored as custom numerics, read by xsys_jax.system.model.
  Geoms are simple capsules and spheres for drawing only (no collisions); their masses only make
  the model compile with sensible inertias.
-->
<mujoco model="panda_dh">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" gravity="0 0 -9.81" integrator="implicitfast"/>

  <custom>
    <numeric name="joint_velocity_limit" data="2.1750 2.1750 2.1750 2.1750 2.6100 2.6100 2.6100"/>
    <numeric name="joint_acceleration_limit" data="15 7.5 10 12.5 15 20 20"/>
    <numeric name="joint_jerk_limit" data="7500 3750 5000 6250 7500 10000 10000"/>
    <numeric name="flange_offset" data="0.107"/>
  </custom>

  <default>
    <joint type="hinge" axis="0 0 1" damping="1" armature="0.1"/>
    <geom contype="0" conaffinity="0" density="500" rgba="0.92 0.92 0.95 1"/>
    <default class="link">
      <geom type="capsule" size="0.045"/>
    </default>
    <default class="knuckle">
      <geom type="sphere" size="0.06" rgba="0.25 0.25 0.3 1"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 -1 2" dir="0 0.5 -1"/>
    <geom name="floor" type="plane" size="1 1 0.01" rgba="0.6 0.65 0.7 1"/>
    <body name="link0" pos="0 0 0">
      <geom name="base" class="link" fromto="0 0 0 0 0 0.333"/>
      <body name="link1" pos="0 0 0.333">
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom class="knuckle"/>
        <body name="link2" pos="0 0 0" axisangle="1 0 0 -1.5707963267948966">
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom class="link" fromto="0 0 0 0 -0.316 0"/>
          <body name="link3" pos="0 -0.316 0" axisangle="1 0 0 1.5707963267948966">
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom class="link" fromto="0 0 0 0.0825 0 0"/>
            <body name="link4" pos="0.0825 0 0" axisangle="1 0 0 1.5707963267948966">
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom class="knuckle"/>
              <geom class="link" fromto="0 0 0 -0.0825 0.384 0"/>
              <body name="link5" pos="-0.0825 0.384 0" axisangle="1 0 0 -1.5707963267948966">
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom class="knuckle" size="0.05"/>
                <body name="link6" pos="0 0 0" axisangle="1 0 0 1.5707963267948966">
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom class="link" fromto="0 0 0 0.088 0 0"/>
                  <body name="link7" pos="0.088 0 0" axisangle="1 0 0 1.5707963267948966">
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom class="link" size="0.035" fromto="0 0 0 0 0 0.107"/>
                    <geom name="flange_marker" type="box" size="0.02 0.06 0.01" pos="0 0 0.107"
                          rgba="0.85 0.35 0.2 1"/>
                    <site name="flange" pos="0 0 0.107" size="0.01"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="act1" joint="joint1" kp="400" kv="40"/>
    <position name="act2" joint="joint2" kp="400" kv="40"/>
    <position name="act3" joint="joint3" kp="400" kv="40"/>
    <position name="act4" joint="joint4" kp="400" kv="40"/>
    <position name="act5" joint="joint5" kp="200" kv="20"/>
    <position name="act6" joint="joint6" kp="200" kv="20"/>
    <position name="act7" joint="joint7" kp="100" kv="10"/>
  </actuator>
</mujoco>
