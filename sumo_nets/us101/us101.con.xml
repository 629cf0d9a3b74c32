<?xml version="1.0" encoding="UTF-8"?>
<!-- Explicit lane connections: a lane without an outgoing connection ends (lane drop). -->
<connections>
    <connection from="u_m1" to="u_m2" fromLane="0" toLane="1"/>
    <connection from="u_m1" to="u_m2" fromLane="1" toLane="2"/>
    <connection from="u_m1" to="u_m2" fromLane="2" toLane="3"/>
    <connection from="u_m1" to="u_m2" fromLane="3" toLane="4"/>
    <connection from="u_m1" to="u_m2" fromLane="4" toLane="5"/>
    <connection from="u_on" to="u_m2" fromLane="0" toLane="0"/>
    <connection from="u_m2" to="u_m3" fromLane="1" toLane="0"/>
    <connection from="u_m2" to="u_m3" fromLane="2" toLane="1"/>
    <connection from="u_m2" to="u_m3" fromLane="3" toLane="2"/>
    <connection from="u_m2" to="u_m3" fromLane="4" toLane="3"/>
    <connection from="u_m2" to="u_m3" fromLane="5" toLane="4"/>
    <connection from="u_m2" to="u_off" fromLane="0" toLane="0"/>
</connections>
