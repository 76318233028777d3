<edges>
    <edge id="main_0" from="n0" to="n1" numLanes="3" speed="24.5872" priority="10"/>
    <edge id="main_1" from="n1" to="n2" numLanes="4" speed="24.5872" priority="10"/>
    <edge id="main_2" from="n2" to="n3" numLanes="3" speed="24.5872" priority="10"/>
    <edge id="main_3" from="n3" to="n4" numLanes="3" speed="24.5872" priority="10"/>
    <edge id="ramp_in" from="r0" to="n1" numLanes="1" speed="24.5872" priority="5"/>
    <edge id="ramp_off" from="n3" to="o1" numLanes="1" speed="24.5872" priority="5"/>
</edges>
