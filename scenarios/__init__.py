"""Where scenes come from: nuScenes (real or the embedded generated copy) and highway-env."""
