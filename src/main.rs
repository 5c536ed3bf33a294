fn main() {
    println!("lkalert");
}
