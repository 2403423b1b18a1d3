"""The fleet's trust: credentials (CA, identities, signing key), the router's access-control
rules generated from the roles, and the registry-side store of adapter signatures."""
