"""The numpy core that training shares with the service: AIS codes, geodesy, resampling, the
feature matrix, kinematics, the rollout and the model card.

Imports go one way: ``training`` imports this package; nothing here imports ``training`` or torch.
"""
