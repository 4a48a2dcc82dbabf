"""The networks, torch only (no mujoco, fcl or h5py): fixed-point solvers (solvers), the implicit
layer and its backward (implicit), the planners (planners/), the mappers (mapper/), and the
loss and metrics they are trained and scored by (metrics)."""
