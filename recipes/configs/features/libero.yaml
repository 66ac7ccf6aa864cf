# LeRobot's LIBERO datasets (FeatureMap.libero()): the agentview and wrist cameras renamed to hvla's;
# observation.state and action already have hvla's layout, and the gripper its convention (-1 open, +1 close).
# Use: --data.path DATASET --data.features "include recipes/configs/features/libero.yaml" (and
# --data.features.image_size N where the model reads N x N images, not the stored 256 x 256).
rename_map:
  observation.images.image: observation.images.agentview
  observation.images.wrist_image: observation.images.wrist
gripper_open: -1.0
gripper_close: 1.0
image_size: null
