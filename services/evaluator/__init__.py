"""DDPG-alone evaluation: `PolicyEvaluator` (evaluator.py, no Zenoh) and `sguide evaluator`
(service.py, the same evaluator fed with the learner's weights over Zenoh)."""

from sguide.services.evaluator.evaluator import EVAL_FIELDS, EvaluationStopped, PolicyEvaluator

__all__ = ["EVAL_FIELDS", "EvaluationStopped", "PolicyEvaluator"]
