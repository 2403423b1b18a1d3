"""`python -m cloud_tasknet [flags]` = `fleet tasknet serve [flags]`."""
from cloud_tasknet.responder import main

raise SystemExit(main())
