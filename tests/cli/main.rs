//! The binary's subcommands as a user runs them, one test binary: `psf`, `restore`, `blur`,
//! `simulate`, `demo`, `bench accuracy`, `bench scale` and `bench service` on files in a
//! temporary folder, checking what they write and that bad input exits non-zero naming the file, line or field.

mod accuracy;
mod captures;
mod demo;
mod psf;
mod refusals;
mod restore;
mod roundtrip;
mod scale;
mod sensors;
mod service_bench;
mod simulate;
