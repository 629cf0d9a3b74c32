<?xml version="1.0" encoding="UTF-8"?>
<!-- Explicit lane connections: a lane without an outgoing connection ends (lane drop). -->
<connections>
    <connection from="w2_a" to="w2_b" fromLane="1" toLane="0"/>
    <connection from="w2_a" to="w2_b" fromLane="2" toLane="1"/>
    <connection from="w2_a" to="w2_b" fromLane="3" toLane="2"/>
    <connection from="w2_a" to="w2_b" fromLane="4" toLane="3"/>
    <connection from="w2_b" to="w2_c" fromLane="1" toLane="0"/>
    <connection from="w2_b" to="w2_c" fromLane="2" toLane="1"/>
    <connection from="w2_b" to="w2_c" fromLane="3" toLane="2"/>
</connections>
