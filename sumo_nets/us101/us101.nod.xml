<?xml version="1.0" encoding="UTF-8"?>
<!-- NGSIM US-101 (Hollywood Fwy) study section, straightened from the real centrelines in shared/data/ngsim_roadway: 640 m, 5 mainline lanes, on-ramp joining an auxiliary lane at x=130 m, auxiliary lane leaving as the off-ramp at x=375 m. -->
<nodes>
    <node id="u0" x="0" y="0"/>
    <node id="u0r" x="0" y="-30"/>
    <node id="u1" x="130" y="0"/>
    <node id="u2" x="375" y="0"/>
    <node id="u3" x="640" y="0"/>
    <node id="u3r" x="640" y="-30"/>
</nodes>
