"""fleshforge: qnn — the quasistatic neural network (paper §3.2; NOTES §3).

Learns d(θ) = x_qs(θ) − x_skin(θ), expressed in the local skinning frame, so
that ``x_net(θ) = skin(θ) + R(θ) d_net(θ)`` reproduces the quasistatic FEM
shape for unseen poses.

- ``config``    frozen configs (CNNConfig, PCAMLPConfig, TrainConfig), unknown keys are errors
- ``data``      the quasistatic HDF5 dataset: ``load_quasistatic``, ``write_quasistatic``
- ``skin``      rotation features, local frames (polar), a minimal LBS (``SkinRig``)
- ``uvmap``     UV rasterisation, displacement images, bilinear read-back with seam averaging
- ``models``    pixel CNN (Jin et al. 2020) and PCA + MLP behind ``model(rotmats) -> d_local``
- ``train``     split by pose, Adam + early stopping, held-out evaluation in mm, interpenetration hook
- ``infer``     ``QNN`` bundle: ``load``/``save``, ``d_local(θ)``, ``x_net(θ)``
- ``export``    TorchScript and ONNX export, verified against the eager model
- ``onnxrt``    the exported QNN in onnxruntime, no torch
- ``synthetic`` a procedural bar with a known nonlinear pose -> displacement map
- ``plots``     error vs time per pose
"""
