<connections>
    <connection from="main_0" to="main_1" fromLane="0" toLane="1"/>
    <connection from="main_0" to="main_1" fromLane="1" toLane="2"/>
    <connection from="main_0" to="main_1" fromLane="2" toLane="3"/>
    <connection from="ramp_in" to="main_1" fromLane="0" toLane="0"/>
    <connection from="main_1" to="main_2" fromLane="1" toLane="0"/>
    <connection from="main_1" to="main_2" fromLane="2" toLane="1"/>
    <connection from="main_1" to="main_2" fromLane="3" toLane="2"/>
    <connection from="main_2" to="main_3" fromLane="0" toLane="0"/>
    <connection from="main_2" to="main_3" fromLane="1" toLane="1"/>
    <connection from="main_2" to="main_3" fromLane="2" toLane="2"/>
    <connection from="main_2" to="ramp_off" fromLane="0" toLane="0"/>
</connections>
