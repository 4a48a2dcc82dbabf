"""The world, without torch: the scene and its MJCF (scene), the swept C-space (cspace), the
MuJoCo image (render), the BFS expert (expert) and the greedy rollout of a policy (policy)."""
