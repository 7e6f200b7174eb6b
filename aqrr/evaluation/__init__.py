"""What a train stage or a sweep cell runs after training: the greedy evaluation, the training's
recording, its summary and plots. No report code lives here, so editing a report never retrains
(docs/study.md).
"""
