"""The library every process of the stack uses: bus sessions (bus), the service runtime (service), deployment
files (deployment), the TOML-to-typed-config loader (config) and the lockstep protocol (lockstep). It imports
only `interfaces`; the services and sim_bridge build on it, and the tools in `tt` on them."""
