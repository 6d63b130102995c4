<!--
  Barrett WAM 7-DoF (wrist version, "wam7w") with a table tennis racket, hanging from the ceiling.
  Every number below is derived in README.md (steps 1-9) from the facts in ../../../docs/reference.md
  (section 1, each with its public source). Body frame of wam_link<i> = standard DH
  frame i (Spong convention, A_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)); the joint i axis is z_{i-1}
  written in frame i. Names are a stable interface: wam_base, wam_j1..wam_j7, site flange, site racket,
  geom racket_face.

  Self-contained: scene.xml includes it, and Pinocchio (pin.buildModelFromMJCF) loads it alone for the
  planner and the driver, so both engines are built from this one description.
-->
<mujoco model="barrett_wam7_racket">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="wam_visual">
      <geom group="1" contype="0" conaffinity="0" rgba="0.85 0.85 0.85 1" mass="0"/>
    </default>
    <default class="wam_collision">
      <geom group="1" contype="0" conaffinity="0" rgba="0.85 0.85 0.85 1" mass="0"/>
    </default>
    <!-- Step 9: with air density set, MuJoCo applies its inertia-box drag to every body that has no
         geom with fluidshape="ellipsoid". The arm's air drag is not modelled (it would be a 0.5 N m
         disturbance from a crude box model); this 1 mm proxy with zero coefficients switches it off. -->
    <default class="fluid_off">
      <geom type="sphere" size="0.001" group="5" contype="0" conaffinity="0" mass="0"
            fluidshape="ellipsoid" fluidcoef="0 0 0 0 0"/>
    </default>
    <default class="racket">
      <geom group="1" contype="0" conaffinity="0" mass="0"/>
    </default>
  </default>
  <worldbody>
    <!-- Step 2: mounting plate at (0, -2.52, 0.91) in W, rotated 180 deg about y (DH z0 points down). -->
    <body name="wam_base" pos="0 -2.52 0.91" quat="0 0 1 0">
      <geom class="wam_visual" type="cylinder" size="0.09 0.02" pos="0 0 -0.02" rgba="0.2 0.2 0.2 1"/>
      <!-- DH frame 0 (shoulder): 0.346 m from the plate along the plate normal, yawed +90 deg. -->
      <site name="wam_dh0" pos="0 0 0.346" quat="0.70710678118654757 0 0 0.70710678118654757" size="0.01"/>
      <geom class="wam_visual" type="cylinder" size="0.06 0.173" pos="0 0 0.173" rgba="0.8 0.8 0.8 1"/>

      <!-- Step 3: link 1 = DH0 * Rx(-pi/2); pos (0,0,0.346) and quat Rz(+pi/2) Rx(-pi/2) in the plate frame. -->
      <body name="wam_link1" pos="0 0 0.346" quat="0.5 -0.5 -0.5 0.5">
        <geom class="fluid_off"/>
        <inertial pos="-0.00443 0.12189 -0.00066" mass="10.7677"
                  fullinertia="0.13488033 0.11328369 0.09046330 -0.00213041 -0.00012485 0.00068555"/>
        <joint name="wam_j1" axis="0 -1 0" range="-2.6 2.6" armature="0.205" damping="0.5"/>
        <geom class="wam_visual" type="cylinder" size="0.07 0.08" quat="0.70710678118654757 0.70710678118654757 0 0" pos="0 0.06 0"/>

        <!-- link 2: a=0, alpha=+pi/2, d=0 -->
        <body name="wam_link2" quat="0.70710678118654757 0.70710678118654757 0 0">
          <geom class="fluid_off"/>
          <inertial pos="-0.00237 0.03106 0.01542" mass="3.8749"
                    fullinertia="0.02140958 0.01377875 0.01558906 0.00027172 0.00002461 -0.00181920"/>
          <joint name="wam_j2" axis="0 1 0" range="-2.0 2.0" armature="0.094" damping="0.5"/>
          <geom class="wam_visual" type="sphere" size="0.075"/>

          <!-- link 3: a=0.045, alpha=-pi/2, d=0.55 -->
          <body name="wam_link3" pos="0.045 0 0.55" quat="0.70710678118654757 -0.70710678118654757 0 0">
            <geom class="fluid_off"/>
            <inertial pos="-0.03826 0.20751 0.00003" mass="1.8023"
                      fullinertia="0.05911077 0.00324550 0.05927043 -0.00249612 0.00000738 -0.00001767"/>
            <joint name="wam_j3" pos="-0.045 0.55 0" axis="0 -1 0" range="-2.8 2.8" armature="0.033" damping="0.5"/>
            <geom name="wam_upper_arm" class="wam_collision" type="capsule" size="0.045" fromto="-0.045 0.50 0 -0.045 0.08 0"/>

            <!-- link 4 (elbow): a=-0.045, alpha=+pi/2, d=0; its origin is the wrist centre's base -->
            <body name="wam_link4" pos="-0.045 0 0" quat="0.70710678118654757 0.70710678118654757 0 0">
              <geom class="fluid_off"/>
              <inertial pos="0.00553408 0.00006822 0.11927695" mass="2.17266212"
                        fullinertia="0.01067491 0.01058659 0.00282036 0.00004503 -0.00135557 -0.00011002"/>
              <joint name="wam_j4" pos="0.045 0 0" axis="0 1 0" range="-0.9 3.1" armature="0.038" damping="0.5"/>
              <geom class="wam_visual" type="sphere" size="0.06" pos="0.045 0 0"/>
              <geom name="wam_forearm" class="wam_collision" type="capsule" size="0.035" fromto="0 0 0.04 0 0 0.26"/>

              <!-- link 5: a=0, alpha=-pi/2, d=0.30 -->
              <body name="wam_link5" pos="0 0 0.3" quat="0.70710678118654757 -0.70710678118654757 0 0">
                <geom class="fluid_off"/>
                <inertial pos="0.00005483 0.02886286 0.00148493" mass="0.35655692"
                          fullinertia="0.00037112 0.00019434 0.00038209 -0.00000008 -0.00000003 -0.00001613"/>
                <joint name="wam_j5" pos="0 0.3 0" axis="0 -1 0" range="-4.76 1.24" armature="0.0015" damping="0.05"/>
                <geom class="wam_visual" type="sphere" size="0.045"/>

                <!-- link 6: a=0, alpha=+pi/2, d=0 -->
                <body name="wam_link6" quat="0.70710678118654757 0.70710678118654757 0 0">
                  <geom class="fluid_off"/>
                  <inertial pos="-0.00005923 -0.01686123 0.02419052" mass="0.40915886"
                            fullinertia="0.00054889 0.00023846 0.00045133 0.00000019 -0.00000010 -0.00004430"/>
                  <joint name="wam_j6" axis="0 1 0" range="-1.6 1.6" armature="0.0015" damping="0.05"/>
                  <geom name="wam_wrist" class="wam_collision" type="capsule" size="0.03" fromto="0 0 0 0 0 0.04"/>

                  <!-- link 7 (tool plate): a=0, alpha=0, d=0.06 -->
                  <body name="wam_link7" pos="0 0 0.06">
                    <geom class="fluid_off"/>
                    <inertial pos="0.00014836 0.00007252 -0.00335185" mass="0.07548270"
                              fullinertia="0.00003911 0.00003877 0.00007614 0.00000019 0 0"/>
                    <joint name="wam_j7" pos="0 0 -0.06" axis="0 0 1" range="-3.0 3.0" armature="0.001" damping="0.01"/>
                    <site name="flange" size="0.012" rgba="1 1 0 1"/>
                    <geom class="wam_visual" type="cylinder" size="0.04 0.006" pos="0 0 -0.006"/>

                    <!-- Step 8: racket, rigidly on the tool plate: handle along z7, face normal along x7,
                         centre 0.24 m beyond the flange (0.30 m from the wrist centre). -->
                    <body name="racket_body" pos="0 0 0">
                      <geom class="fluid_off"/>
                      <inertial pos="0 0 0.2083" mass="0.18" diaginertia="0.001373 0.001157 0.000218"/>
                      <geom name="racket_handle" class="wam_visual" type="box" size="0.012 0.014 0.05" pos="0 0 0.05" rgba="0.55 0.35 0.15 1"/>
                      <geom name="racket_face" class="racket" type="cylinder" size="0.076 0.007" pos="0 0 0.24"
                            quat="0.70710678118654757 0 0.70710678118654757 0" rgba="0.75 0.05 0.05 1"/>
                      <site name="racket" pos="0 0 0.24" quat="0.70710678118654757 0 0.70710678118654757 0" size="0.01"/>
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
    <!-- Step 6: torque motors; ctrlrange = the derived continuous joint torque limits [N m]. -->
    <motor name="wam_m1" joint="wam_j1" ctrlrange="-62.6 62.6" ctrllimited="true"/>
    <motor name="wam_m2" joint="wam_j2" ctrlrange="-84.2 84.2" ctrllimited="true"/>
    <motor name="wam_m3" joint="wam_j3" ctrlrange="-50.1 50.1" ctrllimited="true"/>
    <motor name="wam_m4" joint="wam_j4" ctrlrange="-26.8 26.8" ctrllimited="true"/>
    <motor name="wam_m5" joint="wam_j5" ctrlrange="-6.9 6.9" ctrllimited="true"/>
    <motor name="wam_m6" joint="wam_j6" ctrlrange="-6.9 6.9" ctrllimited="true"/>
    <motor name="wam_m7" joint="wam_j7" ctrlrange="-1.36 1.36" ctrllimited="true"/>
  </actuator>
</mujoco>
