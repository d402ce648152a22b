#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| econgrasp_exporter::fuzz::npy_file(data));
