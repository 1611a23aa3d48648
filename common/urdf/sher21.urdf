<?xml version="1.0"?>
<!--
  Steady-Hand Eye Robot 2.1 (SHER 2.1), kinematic model used by sher-teleop.

  Structure (published, Esfandiari et al., "Cooperative vs. Teleoperation Control of the
  Steady Hand Eye Robot with Adaptive Sclera Force Control", Sec. II): three linear stages
  X, Y, Z, then a rotation and a tilt, tool along -z of the body frame {B} of the handle; the
  tip frame {T} has the orientation of {B} and is shifted along -z_B by the tool length. No
  roll about the tool axis.

  ASSUMPTIONS (SHER 2.1's dimensions are not published):
  - stage travel +-50 mm and speed 10 mm/s (order of magnitude of SHER 2.0, Uneri et al. 2010);
  - rotation joint about the spatial y axis, 90 mm above the handle frame, range +-50 deg;
  - tilt joint about the (rotated) x axis, 60 mm above the handle frame, range +-40 deg;
  - rotation and tilt speed 30 deg/s (0.5236 rad/s);
  - tool length (handle frame origin to tip) 45 mm;
  - all frames aligned with the spatial frame {S} at q = 0 (tool pointing straight down).
  The product-of-exponentials oracle in common/poe.py reads its twists from this file, so a
  change here changes both models together.
-->
<robot name="sher21">
  <link name="base"/>
  <link name="stage_x"/>
  <link name="stage_y"/>
  <link name="stage_z"/>
  <link name="rotation_link"/>
  <link name="tilt_link"/>
  <link name="handle"/>
  <link name="tool_tip"/>

  <joint name="x" type="prismatic">
    <parent link="base"/>
    <child link="stage_x"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.05" upper="0.05" velocity="0.01" effort="100"/>
  </joint>

  <joint name="y" type="prismatic">
    <parent link="stage_x"/>
    <child link="stage_y"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.05" upper="0.05" velocity="0.01" effort="100"/>
  </joint>

  <joint name="z" type="prismatic">
    <parent link="stage_y"/>
    <child link="stage_z"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.05" upper="0.05" velocity="0.01" effort="100"/>
  </joint>

  <joint name="rotation" type="revolute">
    <parent link="stage_z"/>
    <child link="rotation_link"/>
    <origin xyz="0 0 0.20" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.8727" upper="0.8727" velocity="0.5236" effort="10"/>
  </joint>

  <joint name="tilt" type="revolute">
    <parent link="rotation_link"/>
    <child link="tilt_link"/>
    <origin xyz="0 0 -0.03" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.6981" upper="0.6981" velocity="0.5236" effort="10"/>
  </joint>

  <!-- body frame {B}: the handle, where the 6-axis force sensor measures the wrench -->
  <joint name="handle_mount" type="fixed">
    <parent link="tilt_link"/>
    <child link="handle"/>
    <origin xyz="0 0 -0.06" rpy="0 0 0"/>
  </joint>

  <!-- tip frame {T}: same orientation as {B}, shifted along -z_B by the tool length -->
  <joint name="tool" type="fixed">
    <parent link="handle"/>
    <child link="tool_tip"/>
    <origin xyz="0 0 -0.045" rpy="0 0 0"/>
  </joint>
</robot>
