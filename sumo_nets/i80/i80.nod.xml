<?xml version="1.0" encoding="UTF-8"?>
<!-- NGSIM I-80 (Emeryville) study section, straightened from the real centrelines in shared/data/ngsim_roadway: 503 m, 6 lanes (1 = HOV), Powell St on-ramp joining at x=120 m as an acceleration lane that ends at x=240 m. -->
<nodes>
    <node id="i0" x="0" y="0"/>
    <node id="i0r" x="0" y="-30"/>
    <node id="i1" x="120" y="0"/>
    <node id="i2" x="240" y="0"/>
    <node id="i3" x="503" y="0"/>
</nodes>
