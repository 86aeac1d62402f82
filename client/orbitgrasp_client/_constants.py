"""Every default of the client, in one place."""

DEFAULT_BASE_URL = "http://127.0.0.1:8000"
#: Seconds per request (connect, send, wait for the answer). A whole 640 x 480 frame (300k
#: points) took 9 s with the default options on a 2-core CPU, and the cost grows with
#: num_centers (one network forward per neighbourhood): 120 s leaves room for both.
DEFAULT_TIMEOUT_S = 120.0
#: Header that tells the service how long the client waits (it stops working after that).
TIMEOUT_HEADER = "X-Request-Timeout"
ENV_BASE_URL = "ORBITGRASP_URL"
ENV_TOKEN = "ORBITGRASP_TOKEN"

#: Retries after the first try (connect errors and 503 only).
DEFAULT_MAX_RETRIES = 2
#: Backoff before retry ``n`` (0-based): ``min(INITIAL * 2**n, MAX)``, less up to JITTER of it.
INITIAL_RETRY_DELAY_S = 0.5
MAX_RETRY_DELAY_S = 8.0
RETRY_JITTER = 0.25
#: A 503's ``Retry-After`` is honoured up to this many seconds (longer: the backoff above).
MAX_RETRY_AFTER_S = 60.0

#: ``wire_format="auto"`` sends clouds of at least this many points as raw float32
#: (``application/octet-stream``), smaller ones as JSON.
BINARY_MIN_POINTS = 1000

JSON_TYPE = "application/json"
OCTET_TYPE = "application/octet-stream"

#: The service's request limits (a copy of ``orbitgrasp.model.limits``, which the client
#: cannot import; a test of the server's repository checks that the two agree).
MIN_NUM_CENTERS = 1
MAX_NUM_CENTERS = 64
MIN_ORBIT_SAMPLES = 1
MAX_ORBIT_SAMPLES = 360
MIN_TOP_K = 1
MAX_TOP_K = 1000
#: Metres.
MAX_APPROACH_CLEARANCE = 0.3
MAX_TARGET_INDICES = 300_000

#: The service's gripper presets, ``gripper={"preset": name}`` (a copy of the names of
#: ``orbitgrasp.model.grasp.GRIPPERS``; a test of the server's repository checks that the
#: two agree).
GRIPPER_PRESETS = ("panda", "robotiq_2f85")
