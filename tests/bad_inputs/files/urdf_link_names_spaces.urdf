<?xml version="1.0"?>
<robot name="hostile">
  <link name="robot base"/>
  <link name="link one"/>
  <link name="tool flange"/>
  <joint name="j1" type="revolute">
    <parent link="robot base"/>
    <child link="link one"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="link one"/>
    <child link="tool flange"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" effort="1" velocity="1"/>
  </joint>
</robot>
