"""Learners: E2E schedules, tabular Q-learning, DQN and the learning automata module (LAM)."""
