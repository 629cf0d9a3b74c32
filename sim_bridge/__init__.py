"""Everything that touches SUMO: networks' lane metadata, the run loop, SSM-device parsing, recording."""
