"""Learning: datasets, model cards and (with the `train` extra) training.

Generic parts (`card`, `trainer`, `datasets`) serve every learned pipeline; `bev_*`
modules are the bird's-eye-view instance segmentation's. Only `trainer`, `bev_net` and
`bev_train` import PyTorch, and nothing at run time imports them: the service runs
models with onnxruntime alone.
"""
