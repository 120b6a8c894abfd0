"""Training DHC: the Ape-X DQN trainer on Ray and imitation pre-training."""
