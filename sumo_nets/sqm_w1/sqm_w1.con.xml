<?xml version="1.0" encoding="UTF-8"?>
<!-- Explicit lane connections: a lane without an outgoing connection ends (lane drop). -->
<connections>
    <connection from="eb_a" to="eb_b" fromLane="0" toLane="1"/>
    <connection from="eb_a" to="eb_b" fromLane="1" toLane="2"/>
    <connection from="eb_a" to="eb_b" fromLane="2" toLane="3"/>
    <connection from="eb_b" to="eb_c" fromLane="0" toLane="1"/>
    <connection from="eb_b" to="eb_c" fromLane="1" toLane="2"/>
    <connection from="eb_b" to="eb_c" fromLane="2" toLane="3"/>
    <connection from="eb_b" to="eb_c" fromLane="3" toLane="4"/>
    <connection from="wb_a" to="wb_b" fromLane="1" toLane="0"/>
    <connection from="wb_a" to="wb_b" fromLane="2" toLane="1"/>
    <connection from="wb_a" to="wb_b" fromLane="3" toLane="2"/>
    <connection from="wb_a" to="wb_b" fromLane="4" toLane="3"/>
    <connection from="wb_b" to="wb_c" fromLane="1" toLane="0"/>
    <connection from="wb_b" to="wb_c" fromLane="2" toLane="1"/>
    <connection from="wb_b" to="wb_c" fromLane="3" toLane="2"/>
    <connection from="wb_c" to="wb_exit" fromLane="1" toLane="0"/>
    <connection from="wb_c" to="wb_exit" fromLane="2" toLane="1"/>
</connections>
