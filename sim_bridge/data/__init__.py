"""The paper's reference tables as package data (Table 2: disturbance step, Table 3: compute load)."""
