# Lets the examples import the sample controller next to them, as a user's tests would.
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
