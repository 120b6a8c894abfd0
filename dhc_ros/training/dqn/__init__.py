"""The paper's recipe: Ape-X n-step double DQN with prioritized sequence replay and the curriculum (`dhc-train`)."""
