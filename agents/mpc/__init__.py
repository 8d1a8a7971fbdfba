"""The MPC family (paper Sections 5-6, Algorithm 1): one solver core, six agents.

``nominal``, ``tube``, ``stochastic``, ``risk-averse`` (the paper's method), ``cvar`` and
``oracle`` differ only in their parameter scenarios and cost aggregation; see
:mod:`riskmpc.agents.mpc.variants`.
"""

from riskmpc.agents.mpc.agent import MPCAgent
from riskmpc.agents.mpc.aggregation import Aggregator
from riskmpc.agents.mpc.lqr import LqrTable, discrete_lqr, lqr_table
from riskmpc.agents.mpc.solver import PlanningCost, PlanResult, PlanSolver
from riskmpc.agents.mpc.variants import CVaRMPC, NominalMPC, OracleMPC, RiskAverseMPC, StochasticMPC, TubeMPC

__all__ = ["Aggregator", "CVaRMPC", "LqrTable", "MPCAgent", "NominalMPC", "OracleMPC",
           "PlanResult", "PlanSolver", "PlanningCost", "RiskAverseMPC", "StochasticMPC",
           "TubeMPC", "discrete_lqr", "lqr_table"]
