<?xml version="1.0" encoding="UTF-8"?>
<!-- Explicit lane connections: a lane without an outgoing connection ends (lane drop). -->
<connections>
    <connection from="i_m1" to="i_m2" fromLane="0" toLane="1"/>
    <connection from="i_m1" to="i_m2" fromLane="1" toLane="2"/>
    <connection from="i_m1" to="i_m2" fromLane="2" toLane="3"/>
    <connection from="i_m1" to="i_m2" fromLane="3" toLane="4"/>
    <connection from="i_m1" to="i_m2" fromLane="4" toLane="5"/>
    <connection from="i_m1" to="i_m2" fromLane="5" toLane="6"/>
    <connection from="i_on" to="i_m2" fromLane="0" toLane="0"/>
    <connection from="i_m2" to="i_m3" fromLane="1" toLane="0"/>
    <connection from="i_m2" to="i_m3" fromLane="2" toLane="1"/>
    <connection from="i_m2" to="i_m3" fromLane="3" toLane="2"/>
    <connection from="i_m2" to="i_m3" fromLane="4" toLane="3"/>
    <connection from="i_m2" to="i_m3" fromLane="5" toLane="4"/>
    <connection from="i_m2" to="i_m3" fromLane="6" toLane="5"/>
</connections>
