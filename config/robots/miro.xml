<!--
  meshimp MIRO-like arm: a 7-DoF torque-controlled lightweight arm in the style of the
  DLR MIRO (about 10 kg, about 1 m reach, roll-pitch alternating SRS kinematics), with
  the seed paper's dummy tool: a 14 cm probe with a spherical tip (Sec. III).

  Single source for the controller (pinocchio) and the emulator (MuJoCo). Units SI.
  Link inertias: solid cylinders of the link's mass and of its geom's radius r and
  length L, about the centre of mass: Izz = m r^2 / 2, Ixx = Iyy = m (3 r^2 + L^2) / 12.
  Total moving mass 9.7 kg; shoulder (joint 2) to tool tip 1.06 m.
  Joint velocity limits are in the custom numeric "velocity_limit" (rad/s): MJCF has
  no field for them.
-->
<mujoco model="miro_like">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.000333333333" gravity="0 0 -9.81" integrator="implicitfast"/>

  <custom>
    <numeric name="velocity_limit" data="2.0 2.0 2.2 2.2 2.6 2.6 3.0"/>
  </custom>

  <default>
    <!-- joint-level torque control with torque sensing (as on MIRO) leaves little
         friction and damping for the Cartesian controller to see -->
    <joint damping="0.1" frictionloss="0.05" armature="0.05"/>
    <default class="roll">
      <joint axis="0 0 1" range="-2.96 2.96" actuatorfrcrange="-80 80"/>
    </default>
    <default class="pitch">
      <joint axis="0 1 0" range="-2.09 2.09" actuatorfrcrange="-80 80"/>
    </default>
    <geom contype="0" conaffinity="0" rgba="0.75 0.78 0.82 1"/>
  </default>

  <worldbody>
    <body name="base" pos="0 0 0">
      <geom type="cylinder" size="0.07 0.05" pos="0 0 0.05" mass="3.0"/>
      <body name="link1" pos="0 0 0.10">
        <joint name="joint1" class="roll"/>
        <inertial pos="0 0 0.075" mass="2.0" diaginertia="0.00555 0.00555 0.00360"/>
        <geom type="cylinder" size="0.06 0.075" pos="0 0 0.075"/>
        <body name="link2" pos="0 0 0.15">
          <joint name="joint2" class="pitch"/>
          <inertial pos="0 0 0.1" mass="1.8" diaginertia="0.00736 0.00736 0.00272"/>
          <geom type="cylinder" size="0.055 0.1" pos="0 0 0.1"/>
          <body name="link3" pos="0 0 0.20">
            <joint name="joint3" class="roll" actuatorfrcrange="-60 60"/>
            <inertial pos="0 0 0.1" mass="1.6" diaginertia="0.00633 0.00633 0.00200"/>
            <geom type="cylinder" size="0.05 0.1" pos="0 0 0.1"/>
            <body name="link4" pos="0 0 0.20">
              <joint name="joint4" class="pitch" actuatorfrcrange="-60 60"/>
              <inertial pos="0 0 0.1" mass="1.4" diaginertia="0.00538 0.00538 0.00142"/>
              <geom type="cylinder" size="0.045 0.1" pos="0 0 0.1"/>
              <body name="link5" pos="0 0 0.20">
                <joint name="joint5" class="roll" actuatorfrcrange="-30 30"/>
                <inertial pos="0 0 0.1" mass="1.2" diaginertia="0.00448 0.00448 0.00096"/>
                <geom type="cylinder" size="0.04 0.1" pos="0 0 0.1"/>
                <body name="link6" pos="0 0 0.20">
                  <joint name="joint6" class="pitch" actuatorfrcrange="-30 30"/>
                  <inertial pos="0 0 0.04" mass="0.9" diaginertia="0.00076 0.00076 0.00055"/>
                  <geom type="cylinder" size="0.035 0.04" pos="0 0 0.04"/>
                  <body name="link7" pos="0 0 0.08">
                    <joint name="joint7" class="roll" actuatorfrcrange="-20 20"/>
                    <inertial pos="0 0 0.02" mass="0.5" diaginertia="0.00018 0.00018 0.00022"/>
                    <geom type="cylinder" size="0.03 0.02" pos="0 0 0.02"/>
                    <body name="probe" pos="0 0 0.04">
                      <!-- the F/T sensor sits between link7 and the probe: MuJoCo's force
                           sensor reports the force between the site's body and its
                           parent, so the site belongs to the probe, at the flange -->
                      <site name="flange"/>
                      <inertial pos="0 0 0.06" mass="0.3" diaginertia="0.00043 0.00043 0.00002"/>
                      <geom name="probe_shaft" type="cylinder" size="0.012 0.065" pos="0 0 0.065"/>
                      <geom name="probe_tip" type="sphere" size="0.01" pos="0 0 0.13"/>
                      <site name="tool_tip" pos="0 0 0.14"/>
                    </body>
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
    <motor name="tau1" joint="joint1"/>
    <motor name="tau2" joint="joint2"/>
    <motor name="tau3" joint="joint3"/>
    <motor name="tau4" joint="joint4"/>
    <motor name="tau5" joint="joint5"/>
    <motor name="tau6" joint="joint6"/>
    <motor name="tau7" joint="joint7"/>
  </actuator>

  <sensor>
    <force name="ft_force" site="flange"/>
    <torque name="ft_torque" site="flange"/>
  </sensor>
</mujoco>
