<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-14T21:58:44.089935+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="freeway3.nod.xml"/>
        <edge-files value="freeway3.edg.xml"/>
        <connection-files value="freeway3.con.xml"/>
    </input>

    <output>
        <output-file value="freeway3.net.xml"/>
    </output>

    <processing>
        <offset.disable-normalization value="true"/>
    </processing>

    <junctions>
        <no-turnarounds value="true"/>
    </junctions>

</netconvertConfiguration>
-->

<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,0.00" convBoundary="0.00,-40.00,5000.00,0.00" origBoundary="0.00,-40.00,5000.00,0.00" projParameter="!"/>

    <edge id=":n1_0" function="internal">
        <lane id=":n1_0_0" index="0" speed="24.59" length="9.93" shape="1198.42,-1.73 1201.42,-11.20"/>
    </edge>
    <edge id=":n1_1" function="internal">
        <lane id=":n1_1_0" index="0" speed="24.59" length="2.99" shape="1198.43,-8.00 1201.42,-8.00"/>
        <lane id=":n1_1_1" index="1" speed="24.59" length="2.99" shape="1198.43,-4.80 1201.42,-4.80"/>
        <lane id=":n1_1_2" index="2" speed="24.59" length="2.99" shape="1198.42,-1.60 1201.42,-1.60"/>
    </edge>
    <edge id=":n2_0" function="internal">
        <lane id=":n2_0_0" index="0" speed="24.59" length="8.00" shape="1496.00,-8.00 1504.00,-8.00"/>
        <lane id=":n2_0_1" index="1" speed="24.59" length="8.00" shape="1496.00,-4.80 1504.00,-4.80"/>
        <lane id=":n2_0_2" index="2" speed="24.59" length="8.00" shape="1496.00,-1.60 1504.00,-1.60"/>
    </edge>
    <edge id=":n3_0" function="internal">
        <lane id=":n3_0_0" index="0" speed="24.59" length="10.64" shape="3796.02,-8.00 3798.67,-6.99 3800.00,-4.81 3801.32,-2.70 3803.97,-1.92"/>
    </edge>
    <edge id=":n3_1" function="internal">
        <lane id=":n3_1_0" index="0" speed="24.59" length="7.73" shape="3796.02,-8.00 3803.50,-8.00"/>
        <lane id=":n3_1_1" index="1" speed="24.59" length="7.73" shape="3796.02,-4.80 3803.75,-4.80"/>
        <lane id=":n3_1_2" index="2" speed="24.59" length="7.73" shape="3796.02,-1.60 3803.99,-1.60"/>
    </edge>

    <edge id="main_0" from="n0" to="n1" priority="10">
        <lane id="main_0_0" index="0" speed="24.59" length="1198.43" shape="0.00,-8.00 1198.43,-8.00"/>
        <lane id="main_0_1" index="1" speed="24.59" length="1198.43" shape="0.00,-4.80 1198.43,-4.80"/>
        <lane id="main_0_2" index="2" speed="24.59" length="1198.43" shape="0.00,-1.60 1198.42,-1.60"/>
    </edge>
    <edge id="main_1" from="n1" to="n2" priority="10">
        <lane id="main_1_0" index="0" speed="24.59" length="294.58" acceleration="1" shape="1201.42,-11.20 1496.00,-11.20"/>
        <lane id="main_1_1" index="1" speed="24.59" length="294.58" shape="1201.42,-8.00 1496.00,-8.00"/>
        <lane id="main_1_2" index="2" speed="24.59" length="294.58" shape="1201.42,-4.80 1496.00,-4.80"/>
        <lane id="main_1_3" index="3" speed="24.59" length="294.58" shape="1201.42,-1.60 1496.00,-1.60"/>
    </edge>
    <edge id="main_2" from="n2" to="n3" priority="10">
        <lane id="main_2_0" index="0" speed="24.59" length="2292.02" shape="1504.00,-8.00 3796.02,-8.00"/>
        <lane id="main_2_1" index="1" speed="24.59" length="2292.02" shape="1504.00,-4.80 3796.02,-4.80"/>
        <lane id="main_2_2" index="2" speed="24.59" length="2292.02" shape="1504.00,-1.60 3796.02,-1.60"/>
    </edge>
    <edge id="main_3" from="n3" to="n4" priority="10">
        <lane id="main_3_0" index="0" speed="24.59" length="1196.25" shape="3803.50,-8.00 5000.00,-8.00"/>
        <lane id="main_3_1" index="1" speed="24.59" length="1196.25" shape="3803.75,-4.80 5000.00,-4.80"/>
        <lane id="main_3_2" index="2" speed="24.59" length="1196.25" shape="3803.99,-1.60 5000.00,-1.60"/>
    </edge>
    <edge id="ramp_in" from="r0" to="n1" priority="5">
        <lane id="ramp_in_0" index="0" speed="24.59" length="499.89" shape="700.13,-41.59 1198.42,-1.73"/>
    </edge>
    <edge id="ramp_off" from="n3" to="o1" priority="5">
        <lane id="ramp_off_0" index="0" speed="24.59" length="497.49" shape="3803.97,-1.92 4299.87,-41.59"/>
    </edge>

    <junction id="n0" type="dead_end" x="0.00" y="0.00" incLanes="" intLanes="" shape="0.00,0.00 0.00,-9.60"/>
    <junction id="n1" type="priority" x="1200.00" y="0.00" incLanes="ramp_in_0 main_0_0 main_0_1 main_0_2" intLanes=":n1_0_0 :n1_1_0 :n1_1_1 :n1_1_2" shape="1201.42,0.00 1201.42,-12.80 1198.43,-3.34 1198.42,0.00">
        <request index="0" response="0000" foes="0000" cont="0"/>
        <request index="1" response="0000" foes="0000" cont="0"/>
        <request index="2" response="0000" foes="0000" cont="0"/>
        <request index="3" response="0000" foes="0000" cont="0"/>
    </junction>
    <junction id="n2" type="priority" x="1500.00" y="0.00" incLanes="main_1_0 main_1_1 main_1_2 main_1_3" intLanes=":n2_0_0 :n2_0_1 :n2_0_2" shape="1504.00,0.00 1504.00,-9.60 1500.97,-10.43 1499.03,-11.97 1497.79,-12.56 1496.00,-12.80 1496.00,0.00">
        <request index="0" response="000" foes="000" cont="0"/>
        <request index="1" response="000" foes="000" cont="0"/>
        <request index="2" response="000" foes="000" cont="0"/>
    </junction>
    <junction id="n3" type="priority" x="3800.00" y="0.00" incLanes="main_2_0 main_2_1 main_2_2" intLanes=":n3_0_0 :n3_1_0 :n3_1_1 :n3_1_2" shape="3804.11,0.00 3803.84,-3.52 3800.72,-4.92 3799.94,-6.41 3799.15,-7.94 3797.97,-9.12 3796.02,-9.60 3796.02,0.00">
        <request index="0" response="0000" foes="0000" cont="0"/>
        <request index="1" response="0000" foes="0000" cont="0"/>
        <request index="2" response="0000" foes="0000" cont="0"/>
        <request index="3" response="0000" foes="0000" cont="0"/>
    </junction>
    <junction id="n4" type="dead_end" x="5000.00" y="0.00" incLanes="main_3_0 main_3_1 main_3_2" intLanes="" shape="5000.00,-9.60 5000.00,0.00"/>
    <junction id="o1" type="dead_end" x="4300.00" y="-40.00" incLanes="ramp_off_0" intLanes="" shape="4299.74,-43.19 4300.00,-40.00"/>
    <junction id="r0" type="dead_end" x="700.00" y="-40.00" incLanes="" intLanes="" shape="700.00,-40.00 700.26,-43.19"/>

    <connection from="main_0" to="main_1" fromLane="0" toLane="1" via=":n1_1_0" dir="s" state="M"/>
    <connection from="main_0" to="main_1" fromLane="1" toLane="2" via=":n1_1_1" dir="s" state="M"/>
    <connection from="main_0" to="main_1" fromLane="2" toLane="3" via=":n1_1_2" dir="s" state="M"/>
    <connection from="main_1" to="main_2" fromLane="1" toLane="0" via=":n2_0_0" dir="s" state="M"/>
    <connection from="main_1" to="main_2" fromLane="2" toLane="1" via=":n2_0_1" dir="s" state="M"/>
    <connection from="main_1" to="main_2" fromLane="3" toLane="2" via=":n2_0_2" dir="s" state="M"/>
    <connection from="main_2" to="ramp_off" fromLane="0" toLane="0" via=":n3_0_0" dir="s" state="M"/>
    <connection from="main_2" to="main_3" fromLane="0" toLane="0" via=":n3_1_0" dir="s" state="M"/>
    <connection from="main_2" to="main_3" fromLane="1" toLane="1" via=":n3_1_1" dir="s" state="M"/>
    <connection from="main_2" to="main_3" fromLane="2" toLane="2" via=":n3_1_2" dir="s" state="M"/>
    <connection from="ramp_in" to="main_1" fromLane="0" toLane="0" via=":n1_0_0" dir="s" state="M"/>

    <connection from=":n1_0" to="main_1" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":n1_1" to="main_1" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":n1_1" to="main_1" fromLane="1" toLane="2" dir="s" state="M"/>
    <connection from=":n1_1" to="main_1" fromLane="2" toLane="3" dir="s" state="M"/>
    <connection from=":n2_0" to="main_2" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":n2_0" to="main_2" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":n2_0" to="main_2" fromLane="2" toLane="2" dir="s" state="M"/>
    <connection from=":n3_0" to="ramp_off" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":n3_1" to="main_3" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":n3_1" to="main_3" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":n3_1" to="main_3" fromLane="2" toLane="2" dir="s" state="M"/>

</net>
