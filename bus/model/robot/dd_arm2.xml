<!--
  ddarm: a 6-DOF SCARA-type direct-drive arm modelled on the CMU DD Arm II
  (Khosla & Kanade 1987). One robot description, loaded by MuJoCo for the plant
  (true parameters) and by Pinocchio (buildModelFromMJCF) for the dynamics server.

  Frames: world z up, gravity -9.81 m/s^2 along z. At q = 0 the arm is stretched
  along world +x.
    joint 1  base yaw,        axis z (vertical)        link 1: 0.40 m
    joint 2  elbow yaw,       axis z (vertical)        link 2: 0.30 m
    joint 3  forearm pitch,   axis y (horizontal)      loaded by gravity
    joint 4  wrist roll,      axis x (along forearm)
    joint 5  wrist pitch,     axis y
    joint 6  flange roll,     axis x
  Masses and inertias (kg, kg*m^2, about each body's centre of mass) are chosen
  so that the diagonal of M(q=0) is within 10 % of Table 1's identified
  inertias J = (12.3, 2.0, 0.25, 0.007, 0.006, 0.0003) kg*m^2 (tests check it):
  the heavy elbow motor (stator of joint 2) rides on link 1, the joint-3 motor
  and the counterbalanced forearm on link 2. The forearm's centre of mass sits
  0.10 m above the joint-3 axis and nearly on it horizontally, so on T1
  (joint 2 alone at 2 rad/s) joint 3 feels a centrifugal torque in v2^2 larger
  than its gravity torque, as in the paper's Figure 20.
  Joint ranges (rad) are hard stops; actuator ctrlrange is the amplifier's torque
  limit (N*m). The DD Arm II was designed for joint accelerations up to 10 rad/s^2
  (Appendix I); the limits are sized for that: about 1.5x J_j * 10 rad/s^2 plus the
  worst gravity torque (joint 3: about 9 N*m at full pitch), rounded up:
  200, 50, 20, 1, 1, 0.1 N*m. A trajectory near 10 rad/s^2 on joints 1 and 2 at
  once, with their coupling and Coriolis terms, can exceed joint 2's limit, and the
  supervisor's feasibility check refuses it.
  No friction, no armature, no damping: a direct-drive arm has negligible friction.
-->
<mujoco model="dd_arm2">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <option timestep="0.0005" integrator="RK4" gravity="0 0 -9.81"/>
  <default>
    <joint damping="0" armature="0" frictionloss="0"/>
    <geom contype="0" conaffinity="0" rgba="0.7 0.7 0.75 1"/>
  </default>
  <worldbody>
    <body name="link1" pos="0 0 0.5">
      <joint name="joint1" type="hinge" axis="0 0 1" range="-2.8 2.8"/>
      <inertial pos="0.30 0 0" mass="16.0" diaginertia="0.35 1.75 1.75"/>
      <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.06"/>
      <body name="link2" pos="0.4 0 0">
        <joint name="joint2" type="hinge" axis="0 0 1" range="-2.6 2.6"/>
        <inertial pos="0.22 0 0" mass="10.0" diaginertia="0.10 0.45 0.45"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.05"/>
        <body name="link3" pos="0.3 0 0">
          <joint name="joint3" type="hinge" axis="0 1 0" range="-1.5 1.5"/>
          <inertial pos="-0.038 0 0.10" mass="8.0" diaginertia="0.12 0.046 0.15"/>
          <geom type="capsule" fromto="-0.1 0 0.12 0.25 0 0" size="0.04"/>
          <body name="link4" pos="0.25 0 0">
            <joint name="joint4" type="hinge" axis="1 0 0" range="-3.1 3.1"/>
            <inertial pos="0.03 0 0" mass="0.6" diaginertia="0.0035 0.002 0.002"/>
            <geom type="cylinder" fromto="0 0 0 0.06 0 0" size="0.04"/>
            <body name="link5" pos="0.06 0 0">
              <joint name="joint5" type="hinge" axis="0 1 0" range="-2.0 2.0"/>
              <inertial pos="0.03 0 0" mass="0.4" diaginertia="0.0030 0.0045 0.0030"/>
              <geom type="sphere" size="0.035"/>
              <body name="link6" pos="0.07 0 0">
                <joint name="joint6" type="hinge" axis="1 0 0" range="-3.1 3.1"/>
                <inertial pos="0.01 0 0" mass="0.15" diaginertia="0.0003 0.0002 0.0002"/>
                <geom type="cylinder" fromto="0 0 0 0.02 0 0" size="0.03"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="motor1" joint="joint1" ctrlrange="-200 200"/>
    <motor name="motor2" joint="joint2" ctrlrange="-50 50"/>
    <motor name="motor3" joint="joint3" ctrlrange="-20 20"/>
    <motor name="motor4" joint="joint4" ctrlrange="-1 1"/>
    <motor name="motor5" joint="joint5" ctrlrange="-1 1"/>
    <motor name="motor6" joint="joint6" ctrlrange="-0.1 0.1"/>
  </actuator>
</mujoco>
