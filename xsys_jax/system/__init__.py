"""The cross-system pipeline (docs/design.md sections 1-3): the arm's model and kinematics, the network,
reconstruction, prediction, scheduling, the twin, the KPI, the pipeline that chains them and the NumPy
reference it is held to. Nothing here learns."""
