"""Process plumbing every corral process shares, beside the contracts (not one itself).

OS scheduling, process lifetime, free ports, resource readings and the Rerun loggers. Any package may
import it (agents/, sim_server/, launch/); it imports only protocol/'s contracts."""
