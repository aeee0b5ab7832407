"""Offline tools on recordings and logs: process, replay, metrics, report, tune, fault scoring and rehearsal."""
