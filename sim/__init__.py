"""The paper's world: maps, exact geometry, the batch world, the Gymnasium env and the SITL vehicle."""
