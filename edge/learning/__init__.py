"""Learning: datasets, model cards and (with the `train` extra) training.

Generic parts (`card`, `trainer`, `training_run`, `sample_sets`, `datasets`) serve
every learned pipeline; `bev_*` modules are the bird's-eye-view instance
segmentation's, `image_*` the image detector's. Only `trainer`, `training_run`,
`bev_net`, `bev_train` and `image_train` import PyTorch, and nothing at run time
imports them: the service runs models with onnxruntime alone.
"""
