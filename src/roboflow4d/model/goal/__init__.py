"""The optional goal module: keypoints of the start frame and the goal read from them (``ModelConfig.goal``).

- :mod:`~roboflow4d.model.goal.config`: its options (``GoalConfig``, ``ReaderConfig``, ``ReadoutConfig``);
- :mod:`~roboflow4d.model.goal.keypoints`: the table keypoints and the pointer at them;
- :mod:`~roboflow4d.model.goal.reader`: the goal reader (a map trained on the goal's pixel, a glimpse for its
  height) and its fallback on the start frame;
- :mod:`~roboflow4d.model.goal.module`: ``Goal``, what the world model calls: encoding and losses.

The paper reads no goal; the recipes that do are in docs/recipes.md.
"""
