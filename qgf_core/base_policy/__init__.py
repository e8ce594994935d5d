"""The shipped base policy: scripted-expert demonstrations -> a small SmolVLA trained with lerobot's own loss.

    demos.py   record expert demonstrations in the simulator as a LeRobotDataset
    train.py   train a tiny SmolVLA on them with `SmolVLAPolicy.forward` (lerobot's flow-matching loss)
"""
