<nodes>
    <node id="n0" x="0" y="0" type="priority"/>
    <node id="n1" x="1200" y="0" type="priority"/>
    <node id="n2" x="1500" y="0" type="priority"/>
    <node id="n3" x="3800" y="0" type="priority"/>
    <node id="n4" x="5000" y="0" type="priority"/>
    <node id="r0" x="700" y="-40" type="priority"/>
    <node id="o1" x="4300" y="-40" type="priority"/>
</nodes>
