"""The agent's side of the stack: the policy, the agent core and node, the tools and the trainers."""
