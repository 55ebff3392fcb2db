"""The one error type of the message adapters."""

from __future__ import annotations


class AdapterError(ValueError):
    """A ROS message (or the numpy data for one) does not meet the contract.

    The message names the offending field and the problem, e.g.
    ``"header.stamp.nanosec: expected an integer in [0, 999999999], got -1"``.

    Attributes:
        field: dotted path of the offending field (``"fields[x].datatype"``, ``"data"``, ...).
        problem: what was expected and what came.
    """

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f'{field}: {problem}')
        self.field = field
        self.problem = problem
