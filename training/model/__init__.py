"""Model stage: the MDP environment, the CNN actor-critic, PPO, the supervised CNN, augmentation
and ONNX export."""
