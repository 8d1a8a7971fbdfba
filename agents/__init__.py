"""Everything that decides actions: the Agent protocol and registry, estimation, MPC, RL."""

from riskmpc.agents.base import Agent, BaseAgent, ConfigError
from riskmpc.agents.diagnostics import AgentTraits, Diagnostics, Region
from riskmpc.agents.random_agent import RandomAgent
from riskmpc.agents.registry import (
                                     AgentLoadError,
                                     AgentSpec,
                                     DuplicateAgentError,
                                     UnknownAgentError,
                                     agent_traits,
                                     config_keys,
                                     duplicate_agents,
                                     get_agent_spec,
                                     list_agents,
                                     load_agent_class,
                                     make_agent,
)

__all__ = ["Agent", "AgentLoadError", "AgentSpec", "AgentTraits", "BaseAgent", "ConfigError",
           "Diagnostics", "DuplicateAgentError", "RandomAgent", "Region", "UnknownAgentError",
           "agent_traits", "config_keys", "duplicate_agents", "get_agent_spec", "list_agents",
           "load_agent_class", "make_agent"]
