"""LA-GAT: lane-aware graph-attention trajectory prediction (library part; never imports SUMO)."""
